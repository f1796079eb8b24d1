"""The transfer figure: the same walk on both engines, side by side (base path, support foot's ZMP, sole
tilt of the loaded feet), one column per case."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLORS = {"jaxbiped": "tab:blue", "mujoco": "tab:red"}


def plot_transfer(series, robot, out_dir, load_threshold, cases=None, name="transfer.png"):
    """series: {(engine, case): (cfg, StepOut numpy, leading sample axis)}; robot: the package's Robot (its
    sole_length [m]); load_threshold: the vertical force [N] above which a sole counts as loaded (the tilt row
    shows loaded soles only; ``metrics.loaded``'s threshold, ``metrics.LOADED`` times the weight). One column
    per case (default: every case of series, in order). Writes and returns out_dir/name."""
    cases = cases or list(dict.fromkeys(c for _, c in series))
    fig, axes = plt.subplots(3, len(cases), figsize=(3.6 * len(cases), 7.5), sharex=True, squeeze=False)
    for j, case in enumerate(cases):
        for engine, color in COLORS.items():
            if (engine, case) not in series:
                continue
            _, o = series[(engine, case)]
            t = np.asarray(o.t)
            legs = (np.asarray(o.cmd.support) > 0.5).astype(int)
            idx = np.arange(len(t))
            axes[0, j].plot(t, np.asarray(o.q)[:, 0], color=color, lw=1.0, label=engine)
            axes[0, j].plot(t, np.asarray(o.cmd.base_ref)[:, 0], color="k", lw=0.6, ls=":")
            dev = np.asarray(o.zmp_feet)[idx, legs] - np.asarray(o.sole_x)[idx, legs]
            axes[1, j].plot(t, 1e3 * dev, color=color, lw=0.7)
            on = np.asarray(o.fz) > load_threshold
            tilt = np.max(np.where(on, np.abs(np.asarray(o.sole_angle)), 0.0), axis=1)
            axes[2, j].plot(t, tilt, color=color, lw=0.7)
        half = 500.0 * float(robot.sole_length)
        for y in (-half, half):
            axes[1, j].axhline(y, color="0.5", lw=0.6, ls="--")
        axes[2, j].axhline(0.05, color="0.5", lw=0.6, ls="--")
        axes[0, j].set_title(case, fontsize=9)
        axes[2, j].set_xlabel("t [s]")
    axes[0, 0].set_ylabel("base x [m] (dotted: reference)")
    axes[1, 0].set_ylabel("support ZMP - sole centre [mm]")
    axes[2, 0].set_ylabel("loaded sole tilt [rad]")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    path = Path(out_dir) / name
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
