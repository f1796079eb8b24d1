"""Every command's parser: its arguments, help and description (argparse only; the handlers, which import
the study, are ``jaxbiped.cli.<command>``, loaded when that command runs)."""
from __future__ import annotations

from jaxbiped.cli.args import dtype_list, finite, float_list, int_list, positive

def add_simulate(sub):
    """``jaxbiped simulate``'s parser: one run with a push, its figures and summary.json."""
    s = sub.add_parser("simulate", help="simulate one run and write plots")
    s.add_argument("--out", default="out/simulate", help="output folder (default: out/simulate)")
    s.add_argument("--params", default=None, help="parameter file (TOML [params] of dotted paths, e.g. from "
                                                  "`jaxbiped tune`; set \"comp.kind\" = 1 to switch the compensator on)")
    s.add_argument("--steps", type=positive("--steps"), default=4, help="walking steps (default 4)")
    s.add_argument("--push-force", type=finite("--push-force"), default=0.0, help="push from behind [N] (default 0)")
    s.add_argument("--push-start", type=finite("--push-start"), default=1.8, help="push start [s]")
    s.add_argument("--push-duration", type=positive("--push-duration"), default=0.2, help="push duration [s]")
    s.add_argument("--float64", action="store_true", help="simulate in float64 (default float32)")
    s.add_argument("--gif", action="store_true", help="also write a stick-figure animation, OUT/walk.gif")


def add_sweep(sub):
    """``jaxbiped sweep``'s parser: a sweep file into a result store, then its maps."""
    s = sub.add_parser("sweep", help="run a sweep file (TOML) of closed-loop walks into a Zarr store, then plot maps",
                       description="Run a declarative sweep (see sweeps/default.toml) and write labeled results "
                                   "(xarray.open_zarr(PATH)) and stability maps next to PATH.")
    s.add_argument("spec", help="sweep file (TOML), e.g. sweeps/default.toml")
    s.add_argument("--out", required=True, help="result store, e.g. out/default.zarr")
    s.add_argument("--resume", action="store_true", help="continue an interrupted sweep in --out")
    s.add_argument("--no-plot", action="store_true", help="do not draw the maps at the end")
    s.add_argument("--quiet", action="store_true", help="no progress line")
    s.add_argument("--params", default=None,
                   help="parameter file (TOML [params] of dotted paths, e.g. from `jaxbiped tune`) applied under "
                        "the sweep file's [defaults]")
    s.add_argument("--coordinator", default=None,
                   help="HOST:PORT of process 0, to split the sweep over several processes (jax.distributed); "
                        "each process takes every n-th chunk and writes into the same store")
    s.add_argument("--num-processes", type=int, default=None, help="number of processes (with --coordinator)")
    s.add_argument("--process-id", type=int, default=None, help="this process's index (with --coordinator)")


def add_plot(sub):
    """``jaxbiped plot``'s parser: stability maps from a finished store."""
    s = sub.add_parser("plot", help="draw stability maps from saved sweep results",
                       description="Stability maps (PNG and PDF) from a finished sweep store.")
    s.add_argument("path", help="sweep result store (the --out of `jaxbiped sweep`)")
    s.add_argument("--out", default=None, help="folder for the figures (default: next to PATH)")
    s.add_argument("--x", default=None, help="axis on the horizontal (default push.phase)")
    s.add_argument("--y", default=None, help="axis on the vertical (default push.force)")
    s.add_argument("--facet", default=None, help="axis of the small multiples (default: the remaining axis)")


def add_compare(sub):
    """``jaxbiped compare``'s parser: the paired comparison of two values of one axis."""
    s = sub.add_parser("compare", help="paired comparison of two values of one axis of a finished sweep",
                       description="Per cell and overall: the paired difference of success (b - a) on the same "
                                   "pushes, the discordant pairs, the exact McNemar p-value, Holm's correction "
                                   "across cells; a table on stdout, compare.json and a difference map.")
    s.add_argument("path", metavar="STORE", help="sweep result store (the --out of `jaxbiped sweep`)")
    s.add_argument("--axis", default="comp.variant", help="the axis compared along (default comp.variant)")
    s.add_argument("--a", required=True, help="the reference value, e.g. none")
    s.add_argument("--b", required=True, help="the value compared with it, e.g. quintic")
    s.add_argument("--x", default=None, help="cell axis on the map's horizontal (default: every other axis)")
    s.add_argument("--y", default=None, help="cell axis on the map's vertical; axes not kept are pooled")
    s.add_argument("--alpha", type=positive("--alpha"), default=0.05, help="family-wise level (default 0.05)")
    s.add_argument("--all-cells", action="store_true", help="list every cell, also those without a discordant pair")
    s.add_argument("--out", default=None, help="folder for compare.json and the map (default: next to STORE)")


def add_summary(sub):
    """``jaxbiped summary``'s parser: the table of one axis's values."""
    s = sub.add_parser("summary", help="one row per value of an axis of a finished sweep: success, paired test, costs",
                       description="Per value of --axis: success with its n and Wilson 95% interval, the paired "
                                   "difference against --ref on the same pushes (exact McNemar, Holm across the "
                                   "values), and over the successful runs the base rise, footstep change and peak "
                                   "joint torque (mean, 95% interval of the mean, largest); with --boundary the "
                                   "critical push over the gait cycle. A Markdown table on stdout, summary.json.")
    s.add_argument("path", metavar="STORE", help="sweep result store (the --out of `jaxbiped sweep`)")
    s.add_argument("--axis", default="comp.variant", help="the axis of the rows (default comp.variant)")
    s.add_argument("--ref", default=None, help="the value the others are compared with (default: the first)")
    s.add_argument("--boundary", default=None, help="a boundary.json of `jaxbiped boundary` on the same axis")
    s.add_argument("--alpha", type=positive("--alpha"), default=0.05, help="family-wise level (default 0.05)")
    s.add_argument("--out", default=None, help="folder for summary.json (default: next to STORE)")


def _add_study(sub, name, table, help, description):
    """A study command over a sweep file with a ``[table]`` section: SPEC, --out DIR, --params, --quiet."""
    s = sub.add_parser(name, help=help, description=description)
    s.add_argument("spec", help=f"{name} spec (a sweep file with a [{table}] table), e.g. sweeps/{name}.toml")
    s.add_argument("--out", required=True, help=f"output folder, e.g. out/{name}")
    s.add_argument("--params", default=None, help="parameter file applied under the spec's [defaults]")
    s.add_argument("--quiet", action="store_true", help="no progress lines")


def add_boundary(sub):
    """``jaxbiped boundary``'s parser: the critical push by batched bisection."""
    _add_study(sub, "boundary", "boundary",
               help="critical push (50 %% success) per phase and variant, by batched bisection",
               description="For each point of the spec's axes, the value of [boundary] name (push.force) at which "
                           "the ensemble's success crosses 50 %, by bisection of all points at once (one compiled "
                           "batch per iteration); writes DIR/boundary.json and boundary.png.")


def add_mfpt(sub):
    """``jaxbiped mfpt``'s parser: the mean first-passage time under random pushes."""
    _add_study(sub, "mfpt", "mfpt",
               help="mean first-passage time: steps walked before a fall under random pushes",
               description="Long walks under random pushes (at most one per gait step, seeded, the same sequences "
                           "for every compensator setting); the mean number of steps before a fall with its "
                           "interval (survivors censored at the horizon), the paired comparison of the settings, "
                           "DIR/mfpt.json and DIR/survival.png.")


def add_transfer(sub):
    """``jaxbiped transfer``'s parser: the controller on the package's physics and on MuJoCo's."""
    s = sub.add_parser("transfer", help="the same walking controller on the package's physics and on MuJoCo's",
                       description="Walk the paper's study cases (or a small push map with --forces and --phases) "
                                   "with the package's controller on its own physics and, with --engine mujoco, "
                                   "closing the loop on MuJoCo's physics of the exported robot; writes "
                                   "DIR/transfer.json (fall, steps, sole tilt, slide, ZMP on the sole edge, peak "
                                   "normal force per walk and engine) and DIR/transfer.png.")
    s.add_argument("--engine", choices=("jaxbiped", "mujoco"), default="mujoco",
                   help="mujoco (default): both engines; jaxbiped: the package's only")
    s.add_argument("--out", required=True, help="output folder, e.g. out/transfer")
    s.add_argument("--cases", default=None, help="comma-separated study cases (default: all of the paper's)")
    s.add_argument("--forces", type=float_list("--forces"), default=None, help="grid mode: push forces [N]")
    s.add_argument("--phases", type=float_list("--phases"), default=None,
                   help="grid mode: push phases in the gait cycle, 0..1")
    s.add_argument("--solref-timeconst", type=positive("--solref-timeconst"), default=0.02,
                   help="MuJoCo contact solref time constant [s] (default 0.02)")
    s.add_argument("--dampratio", type=positive("--dampratio"), default=1.0,
                   help="MuJoCo contact solref damping ratio (default 1)")
    s.add_argument("--friction", type=positive("--friction"), default=None,
                   help="MuJoCo friction coefficient (default: the package's ground, 0.8)")
    s.add_argument("--t-end", type=positive("--t-end"), default=None,
                   help="walk length [s] (default: 5.2 for the cases, 1 s after the last push for a grid)")
    s.add_argument("--quiet", action="store_true", help="no progress lines")


def add_reproduce(sub):
    """``jaxbiped reproduce``'s parser: the paper's simulation study."""
    s = sub.add_parser("reproduce", help="the paper's simulation study (Figs. 4-8): metrics.json, report.md, figures",
                       description="Simulate the paper's Sec. 5 cases (nominal walk; a 15 N push with no "
                                   "compensator, cubic and quintic return, ref. [9]) as one batch, and write "
                                   "metrics.json, report.md (claims vs our numbers) and fig4-fig8 PNGs.")
    s.add_argument("--out", default="out/reproduce", help="output folder (default: out/reproduce)")
    s.add_argument("--float64", action="store_true", help="simulate in float64 (default float32)")
    s.add_argument("--t-end", type=positive("--t-end"), default=5.2,
                   help="end of the simulation [s] (default and maximum 5.2, the end of the 4-step walk; shorter "
                        "only for quick tests: the report then says it is not the study)")
    s.add_argument("--params", default=None, help="parameter file (e.g. tuned gains): its comp.* entries apply "
                                                  "to every compensated case (not kind/order)")


def add_bench(sub):
    """``jaxbiped bench``'s parser: the throughput benchmark."""
    s = sub.add_parser("bench", help="throughput of the closed-loop step (vmapped metrics.evaluate) vs MuJoCo",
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


def add_tune(sub):
    """``jaxbiped tune``'s parser: gradient tuning of the compensator's gains."""
    s = sub.add_parser("tune", help="tune the compensator's gains by gradient descent through the closed-loop walk",
                       description="Minimize a smooth push-robustness objective over a batch of pushes by optax "
                                   "(gradients through the closed-loop rollout), write DIR/tuned_params.toml (for "
                                   "--params), DIR/objective.png, DIR/history.json, and evaluate default vs tuned "
                                   "gains on held-out pushes: DIR/evaluation.json, DIR/stability_map.png.")
    s.add_argument("spec", help="tuning spec (TOML), e.g. sweeps/tune.toml")
    s.add_argument("--out", required=True, help="output folder, e.g. out/tune (its tune outputs are replaced)")
    s.add_argument("--iterations", type=positive("--iterations"), default=None,
                   help="optimizer iterations (default: the spec's tune.iterations)")
    s.add_argument("--lr", type=positive("--lr"), default=None, help="learning rate (default: the spec's)")
    s.add_argument("--optimizer", choices=("adam", "adamw", "sgd", "rmsprop", "adabelief", "lion"), default=None,
                   help="optax optimizer (default: the spec's tune.optimizer, adam)")
    s.add_argument("--no-heldout", action="store_true", help="skip the held-out evaluation and the stability map")
    s.add_argument("--grad", choices=("ad", "fd"), default=None,
                   help="gradient of every tuned gain: ad = forward-mode automatic differentiation through the "
                        "rollout, fd = central differences of the objective (h_max is always fd: its automatic "
                        "gradient is 0); default: the spec's")


# the commands, in the order `jaxbiped --help` lists them: (name, its parser)
COMMANDS = (("simulate", add_simulate), ("sweep", add_sweep), ("plot", add_plot), ("compare", add_compare),
            ("summary", add_summary), ("boundary", add_boundary), ("mfpt", add_mfpt), ("transfer", add_transfer),
            ("reproduce", add_reproduce), ("bench", add_bench), ("tune", add_tune))
