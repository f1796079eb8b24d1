"""``jaxbiped bench``: the throughput benchmark (``jaxbiped.study.bench``): a table, --json records; exit
status 1 when a measurement failed."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from jaxbiped.cli import inputs
from jaxbiped.errors import UsageError
from jaxbiped.study import bench
from jaxbiped.study import spec as specs


def run(args):
    """Check --json, --studies and --mjx before any measurement, benchmark, print the table, write the records
    (non-finite floats as null)."""
    path = _json_path(args.json)
    studies = _studies(args.studies)
    if args.mjx and not bench.mjx_available():
        raise UsageError("--mjx: MJX is not installed (pip install mujoco-mjx)")
    records, errors = bench.run(batches=args.batches, dtypes=args.dtypes or bench.DTYPES, quick=args.quick,
                                flags=False if args.no_flags else None, log=lambda m: print(m, file=sys.stderr),
                                studies=studies, mjx=args.mjx)
    print(bench.format_table(records))
    if path is not None:
        clean = [{k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()}
                 for r in records]
        path.write_text(json.dumps(clean, indent=1) + "\n")
        print(f"wrote {path}", file=sys.stderr)
    if errors or not records:
        print("jaxbiped bench: failed: " + "; ".join(errors or ["no records"]), file=sys.stderr)
        raise SystemExit(1)


def _json_path(json_arg):
    """The --json file as a Path (None without it), checked writable now, not after minutes of benchmarking."""
    if json_arg is None:
        return None
    path = Path(json_arg)
    if path.is_dir():
        raise UsageError(f"--json: {str(path)!r} is a folder, expected a file name")
    if not path.parent.is_dir():
        raise UsageError(f"--json: folder {str(path.parent)!r} does not exist")
    existed = path.exists()
    try:
        path.open("a").close()
    except OSError as e:
        raise UsageError(f"--json: cannot write {str(path)!r}: {e.strerror}")
    if not existed:
        path.unlink()
    return path


def _studies(studies_arg):
    """The --studies files as Paths (None without the option: the benchmark's default studies; 'none': no
    study), each loaded now so that a bad file fails before the benchmark."""
    if studies_arg is None:
        return None
    studies = [Path(x) for x in studies_arg.split(",") if x.strip() and x.strip() != "none"]
    for p in studies:
        if not p.is_file():
            raise UsageError(f"--studies: no such file {str(p)!r}")
        kind = specs.file_kind(p)
        if kind in ("mfpt", "tune"):
            raise UsageError(f"--studies: {p} is {'an' if kind == 'mfpt' else 'a'} {kind} spec (run it with "
                             f"{inputs.run_line(kind, p)}); the benchmark times sweep and boundary files")
        specs.load_spec(p)
    return studies
