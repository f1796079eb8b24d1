"""The sweep's result store (Zarr; numpy, zarr and xarray only, no JAX), and the lock that keeps one writer.

While a sweep runs, per-run results go to flat arrays (group ``runs``), one Zarr chunk per sweep chunk, each
followed by its ``done`` flag, so a killed process loses at most the chunk in flight and ``--resume``
continues. At the end the labeled N-D dataset (dims = axes + ``member``, coordinates = axis values, attrs =
metadata) is written at the store's root, with its metadata consolidated: ``open_results(path)``
(``xarray.open_zarr``). Beside the per-run results it holds each ensemble draw (``jitter_<path>``, per run, SI)
and, per cell (every dim but ``member``), the success count ``n_success`` of the ``n_valid`` runs that did not
diverge, the rate and its Wilson 95 % interval (``success_rate``, ``success_ci_low``, ``success_ci_high``).
"""
from __future__ import annotations

import importlib.metadata
import json
import os
import warnings
from pathlib import Path

import numpy as np
import zarr

from jaxbiped.errors import SpecError
from jaxbiped.study import stats


def _version(dist):
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def check_writable(path):
    """Raise SpecError unless a new store can be created at ``path`` (its folder is made if missing): the
    check a sweep makes before it compiles."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        probe = path.with_name(path.name + ".probe")
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise SpecError(f"output {str(path)!r} cannot be written: {e.strerror}")


class Store:
    """The Zarr result store (see module docstring). Opened exclusively with a lock file."""

    def __init__(self, path, spec, resume: bool, fields=None, derived=None):
        """path: the store; spec: the sweep's ``Spec``; resume: continue an existing store of the same spec;
        fields: {name: numpy dtype} of the per-run results (bool or float; required for a new store);
        derived: {name: function of the fields' N-D arrays} added to the labeled dataset (e.g. success)."""
        self.path = Path(path)
        self.spec = spec
        self.derived = derived or {}
        self.lock = self.path.with_name(self.path.name + ".lock")
        meta = self._meta()
        if self.path.exists():
            if not resume:
                raise SpecError(f"output {str(self.path)!r} exists; pass --resume to continue it or choose another path")
            try:
                g = zarr.open_group(str(self.path), mode="r+")
            except Exception as e:  # noqa: BLE001 - any failure to open means it is not ours
                raise SpecError(f"output {str(self.path)!r} is not a jaxbiped sweep store ({type(e).__name__})")
            old = json.loads(g.attrs.get("jaxbiped_meta", "{}"))
            if any(old.get(k) != meta[k] for k in ("spec_text", "dtype", "defaults")):
                raise SpecError(f"--resume: {str(self.path)!r} was written by a different sweep file, parameter "
                                f"file or dtype")
            self.g = g
        else:
            check_writable(self.path)
            try:
                g = zarr.open_group(str(self.path), mode="w")
            except OSError as e:
                raise SpecError(f"output {str(self.path)!r} cannot be written: {e.strerror}")
            g.attrs["jaxbiped_meta"] = json.dumps(meta)
            runs = g.require_group("runs")
            n, c = spec.n_runs, spec.chunk_size
            for m, dt in fields.items():
                dt = np.dtype(dt)
                runs.create_array(m, shape=(n,), chunks=(c,), dtype=dt, fill_value=False if dt == bool else np.nan)
            runs.create_array("done", shape=(self.n_chunks,), chunks=(1,), dtype=bool, fill_value=False)
            self.g = g

    @property
    def n_chunks(self):
        return -(-self.spec.n_runs // self.spec.chunk_size)

    @property
    def fields(self):
        """Names of the per-run result arrays."""
        return [k for k in self.g["runs"].array_keys() if k != "done"]

    def _meta(self):
        return dict(spec_text=self.spec.text, name=self.spec.name, dtype=self.spec.dtype, seed=self.spec.seed,
                    shape=list(self.spec.shape), jaxbiped_version=_version("jaxbiped"), jax_version=_version("jax"),
                    defaults={k: (v if isinstance(v, str) else float(v)) for k, v in self.spec.defaults.items()})

    def done(self):
        return np.asarray(self.g["runs/done"][:])

    def write_chunk(self, i, res):
        sl = slice(i * self.spec.chunk_size, min((i + 1) * self.spec.chunk_size, self.spec.n_runs))
        for m in self.fields:
            self.g[f"runs/{m}"][sl] = res[m]
        self.g["runs/done"][i] = True  # after the data: a chunk killed mid-write is redone on resume

    def finalize(self, cols):
        """Write the labeled N-D dataset at the store root (xarray) and consolidate its metadata."""
        spec = self.spec
        shape = spec.shape
        dims = self._dims()
        data = {m: (dims, np.asarray(self.g[f"runs/{m}"][:]).reshape(shape)) for m in sorted(self.fields)}
        arrays = {k: v[1] for k, v in data.items()}
        for name, fn in self.derived.items():
            data[name] = (dims, np.asarray(fn(arrays)))
        for p, noise in cols.get("__perturb__", {}).items():
            data[f"jitter_{p}"] = (dims, np.asarray(noise, float).reshape(shape))
        if "success" in data and "diverged" in data:
            k, n = stats.cell_counts(data["success"][1] > 0.5, data["diverged"][1], axis=-1)
            centre, lo, hi = stats.wilson(k, n)
            data.update(n_success=(dims[:-1], k.astype("i8")), n_valid=(dims[:-1], n.astype("i8")),
                        success_rate=(dims[:-1], np.where(n > 0, k / np.maximum(n, 1), np.nan)),
                        success_ci_low=(dims[:-1], lo), success_ci_high=(dims[:-1], hi))
        coords = {}
        if spec.mode == "random":
            for a in spec.axes:
                coords[a.path] = (("sample",), cols[a.path][:: spec.ensemble_n])
        else:
            for a in spec.axes:
                coords[a.path] = (a.path,), (np.asarray(a.values, str) if a.si is None else a.si)
        coords["member"] = np.arange(spec.ensemble_n)
        import xarray as xr  # here, not at import: a sweep needs it only at its end (0.5 s of its start)

        ds = xr.Dataset({k: v for k, v in data.items()}, coords=coords)
        ds.attrs["jaxbiped_meta"] = self.g.attrs["jaxbiped_meta"]
        ds.attrs["description"] = spec.description
        ds.attrs["units"] = "SI: m, s, N, rad, m/s^2; success = not fell and not diverged"
        ds.attrs["paired_axes"] = json.dumps(list(spec.paired))
        ds.attrs["ensemble_n"] = int(spec.ensemble_n)
        with warnings.catch_warnings():  # fixed-length unicode coordinates have no Zarr v3 spec yet
            warnings.simplefilter("ignore")
            ds.to_zarr(str(self.path), mode="a", consolidated=False)
            zarr.consolidate_metadata(str(self.path))

    def acquire(self):
        """Take the store's lock file (this process's pid in it), or SpecError if a live process holds it; a
        stale lock of a killed run is taken over."""
        try:
            fd = os.open(self.lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            os.write(fd, str(os.getpid()).encode())
            os.close(fd)
        except FileExistsError:
            pid = self.lock.read_text().strip() if self.lock.exists() else "?"
            if pid.isdigit() and _pid_alive(int(pid)):
                raise SpecError(f"output {str(self.path)!r} is being written by another sweep (pid {pid}); wait for it")
            self.lock.write_text(str(os.getpid()))

    def release(self):
        if self.lock.exists():
            self.lock.unlink()

    def _dims(self):
        if self.spec.mode == "random":
            return ("sample", "member")
        return tuple(a.path for a in self.spec.axes) + ("member",)



def _pid_alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def open_results(path):
    """The labeled dataset of a finished sweep: ``xarray.open_zarr(path)``; SpecError (one line) if ``path`` is
    not one."""
    try:
        with warnings.catch_warnings():  # a store finalized by an older version has no consolidated metadata
            warnings.simplefilter("ignore", RuntimeWarning)
            import xarray as xr

            ds = xr.open_zarr(str(path), consolidated=None)
    except Exception as e:  # noqa: BLE001 - whatever zarr or xarray raise: it is not a finished sweep
        raise SpecError(f"{str(path)!r} is not a finished jaxbiped sweep ({type(e).__name__}: {e})")
    if "success" not in ds:
        raise SpecError(f"{str(path)!r} is not a finished jaxbiped sweep (no 'success' results; an unfinished "
                        f"sweep continues with --resume)")
    return ds
