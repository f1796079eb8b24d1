"""``jaxbiped bench``: the throughput benchmark (``jaxbiped.study.bench``): a table, --json records; exit
status 1 when a measurement failed."""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from jaxbiped.cli import COMMANDS, inputs
from jaxbiped.cli.args import dtype_list, int_list
from jaxbiped.errors import UsageError
from jaxbiped.study import bench
from jaxbiped.study import spec as specs


def add(sub):
    """``jaxbiped bench``'s parser: the throughput benchmark."""
    s = sub.add_parser("bench", help=COMMANDS["bench"],
                       description="Env-steps/s of the full closed-loop sweep step at batch 1..16384 in float32 and "
                                   "float64 (each dtype in a fresh process), MuJoCo's multithreaded rollout of the "
                                   "exported robot alongside, and variants (XLA options, device count, constant parameters, PD controller) at batch 4096.")
    s.add_argument("--json", default=None, metavar="PATH", help="also write the records as a JSON list to PATH")
    s.add_argument("--quick", action="store_true", help="batch 64, 20 steps per call (a smoke test of the harness)")
    s.add_argument("--batches", type=int_list("--batches"), default=None,
                   help="comma-separated batch sizes (default 1,64,256,1024,4096,16384)")
    s.add_argument("--dtypes", type=dtype_list, default=None, help="float32,float64 (default both)")
    s.add_argument("--no-flags", action="store_true", help="skip the variants at batch 4096")
    s.add_argument("--studies", default=None, metavar="FILES",
                   help="comma-separated sweep or boundary files whose walks/s to time (default, unless --quick: "
                        "sweeps/default.toml and sweeps/boundary.toml; 'none' for none)")
    s.add_argument("--mjx", action="store_true",
                   help="also time MJX (mujoco-mjx) on the MuJoCo task, on JAX's default backend (a GPU where there "
                        "is one; slow on a CPU)")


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
