"""``jaxbiped mfpt``: the mean first-passage time under random pushes per compensator setting
(``jaxbiped.study.mfpt``): DIR/mfpt.json, and DIR/survival.png (``jaxbiped.plots.mfpt``)."""
from __future__ import annotations

from jaxbiped.cli import inputs, process
from jaxbiped.cli.args import out_dir
from jaxbiped.plots import mfpt as plots
from jaxbiped.study import mfpt


def run(args):
    """Walk, print the summary, write mfpt.json (the study) and survival.png (drawn from its results)."""
    inputs.check_kind(args.spec, "mfpt")
    ms = mfpt.load_mfpt(args.spec)
    if args.params:
        ms.spec.defaults = {**inputs.params_file(args.params), **ms.spec.defaults}
    process.x64(ms.spec.dtype)
    out = out_dir(args.out)
    res = mfpt.run_mfpt(ms, out, progress=not args.quiet)
    print(mfpt.summary(res))
    print(f"wrote {out / 'mfpt.json'}")
    print(f"wrote {plots.plot_survival(res, out)}")
