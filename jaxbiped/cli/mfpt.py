"""``jaxbiped mfpt``: the mean first-passage time under random pushes per compensator setting
(``jaxbiped.study.mfpt``): DIR/mfpt.json, and DIR/survival.png (``jaxbiped.plots.mfpt``)."""
from __future__ import annotations

from jaxbiped.cli import COMMANDS, inputs, process
from jaxbiped.cli.args import add_study, out_dir
from jaxbiped.plots import mfpt as plots
from jaxbiped.study import mfpt


def add(sub):
    """``jaxbiped mfpt``'s parser: the mean first-passage time under random pushes."""
    add_study(sub, "mfpt", "mfpt",
               help=COMMANDS["mfpt"],
               description="Long walks under random pushes (at most one per gait step, seeded, the same sequences "
                           "for every compensator setting); the mean number of steps before a fall with its "
                           "interval (survivors censored at the horizon), the paired comparison of the settings, "
                           "DIR/mfpt.json and DIR/survival.png.")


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
