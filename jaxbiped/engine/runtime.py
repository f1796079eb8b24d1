"""Process set-up that the CLI applies before any work: the XLA CPU devices (``cpu_devices_flag``) and JAX's
persistent compilation cache (``compilation_cache_dir``, ``enable_compilation_cache``).

The functions compute what the settings should be (and ``enable_compilation_cache`` applies the cache's);
``jaxbiped.cli`` applies them, first thing: the XLA flags must be set before JAX creates its backend.
"""
from __future__ import annotations

import os
from pathlib import Path

import jax

from jaxbiped.errors import UsageError

MAX_CPU_DEVICES = 8


def cpu_devices_flag(environ=None):
    """Split the host CPU into one XLA device per core (at most ``MAX_CPU_DEVICES``) unless the user chose:
    returns the XLA_FLAGS value to use (the environment's, or it plus
    ``--xla_force_host_platform_device_count=N``). environ: the environment to read (default ``os.environ``).

    Why: XLA's CPU runtime spreads one program's small kernels over the cores poorly (a step is ~250 kernels of
    a few microseconds); sweeps and the benchmark shard their batch over the local devices instead, one shard
    per core. Measured on 2 cores, batch 4096 float32: 1.09 -> 1.53 M env-steps/s (docs/performance.md). Outcomes are
    the same and floats agree to round-off (tests/study/test_sweep.py). Set JAXBIPED_CPU_DEVICES=1 to keep one device,
    or put the flag in XLA_FLAGS yourself. Only the CPU platform is affected; it must be set before JAX creates
    its backend, which is why the CLI does it first thing. UsageError for a JAXBIPED_CPU_DEVICES that is not a
    whole number >= 1."""
    env = os.environ if environ is None else environ
    flags = env.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" in flags:
        return flags
    raw = env.get("JAXBIPED_CPU_DEVICES")
    if raw is None:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        n = min(n, MAX_CPU_DEVICES)
    else:
        try:
            n = int(raw)
        except ValueError:
            raise UsageError(f"JAXBIPED_CPU_DEVICES must be a whole number >= 1, got {raw!r}")
        if n < 1:
            raise UsageError(f"JAXBIPED_CPU_DEVICES must be a whole number >= 1, got {raw!r}")
    return (flags + f" --xla_force_host_platform_device_count={n}").strip() if n > 1 else flags


_CACHE_OFF = ("", "0", "off", "none", "false", "no")
CACHE_MAX_BYTES = 1 << 30


def compilation_cache_dir(environ=None):
    """Where the CLI keeps XLA's compiled programs between runs (JAX's persistent compilation cache), or None:
    ``JAXBIPED_CACHE_DIR`` if set (``off``/``0``/empty: no cache), else ``$XDG_CACHE_HOME/jaxbiped/xla``
    (default ``~/.cache/jaxbiped/xla``). environ: the environment to read (default ``os.environ``).

    Why: compiling the sweep's programs is most of a small sweep's time (the default map's evaluator: 4.6 s
    cold on 2 cores, trace and lowering 0.7 s of it, beside the warm-start walk's program); from the cache a
    program loads in ~0.3 s, so a rerun of any sweep configuration, or a sweep of other values on the same
    axes, compiles in ~1 s. A program is found again only when it is the same computation with the same
    shapes, XLA options and jax/jaxlib version (JAX's cache key), so a cached program is the program XLA
    would build."""
    env = os.environ if environ is None else environ
    raw = env.get("JAXBIPED_CACHE_DIR")
    if raw is not None:
        return None if raw.strip().lower() in _CACHE_OFF else Path(raw).expanduser()
    base = env.get("XDG_CACHE_HOME")
    if not base:
        try:
            base = str(Path.home() / ".cache")
        except RuntimeError:  # no home directory: no cache
            return None
    return Path(base) / "jaxbiped" / "xla"


def enable_compilation_cache(path):
    """Point JAX's persistent compilation cache at ``path`` (created; an unusable path disables the cache
    quietly: it only saves time) and return whether it did. Programs that compile in under a second are not
    stored; past ``CACHE_MAX_BYTES`` the least recently used entries are evicted."""
    if path is None:
        return False
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK):
            return False
    except OSError:
        return False

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)  # least recently used evicted
    return True
