"""``jaxbiped plot``: stability maps from a finished sweep store (``jaxbiped.plots.maps``; no JAX)."""
from __future__ import annotations

from pathlib import Path

from jaxbiped.cli import COMMANDS
from jaxbiped.errors import UsageError
from jaxbiped.plots import maps


def add(sub):
    """``jaxbiped plot``'s parser: stability maps from a finished store."""
    s = sub.add_parser("plot", help=COMMANDS["plot"],
                       description="Stability maps (PNG and PDF) from a finished sweep store.")
    s.add_argument("path", help="sweep result store (the --out of `jaxbiped sweep`)")
    s.add_argument("--out", default=None, help="folder for the figures (default: next to PATH)")
    s.add_argument("--x", default=None, help="axis on the horizontal (default push.phase)")
    s.add_argument("--y", default=None, help="axis on the vertical (default push.force)")
    s.add_argument("--facet", default=None, help="axis of the small multiples (default: the remaining axis)")


def run(args):
    """Draw the maps of the store at args.path into args.out (default: next to it), print the summary."""
    if not Path(args.path).exists():
        raise UsageError(f"PATH: no sweep results at {args.path!r}")
    try:
        files = maps.plot_maps(args.path, out_dir=args.out, x=args.x, y=args.y, facet=args.facet)
    except ValueError as e:
        raise UsageError(str(e))
    except (KeyError, FileNotFoundError) as e:
        raise UsageError(f"PATH: {args.path!r} is not a finished jaxbiped sweep ({e})")
    print(maps.summary(args.path))
    for f in files:
        print(f"wrote {f}")
