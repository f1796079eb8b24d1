"""``jaxbiped plot``: stability maps from a finished sweep store (``jaxbiped.plots.maps``; no JAX)."""
from __future__ import annotations

from pathlib import Path

from jaxbiped.errors import UsageError
from jaxbiped.plots import maps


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
