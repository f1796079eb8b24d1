"""float32 vs float64 on the default stability map: the fraction of runs with the same outcome, and where the
disagreements are.

    jaxbiped sweep sweeps/default.toml --out out/d32.zarr --no-plot
    sed 's/dtype = "float32"/dtype = "float64"/' sweeps/default.toml > out/default64.toml
    jaxbiped sweep out/default64.toml --out out/d64.zarr --no-plot
    python analysis/scripts/f32_f64_agreement.py out/d32.zarr out/d64.zarr

Measured 2026-12-13 at bc32b78, on the 2040-walk map of that date: 99.1 % agreement, 18 disagreements, each within 1.5 N (one or two grid
cells) of the float64 map's fall boundary, with min ZMP margins within a few mm of the sole's edge.
"""
import sys

import numpy as np
import xarray as xr


def main(p32, p64):
    a, b = xr.open_zarr(p32, consolidated=False), xr.open_zarr(p64, consolidated=False)
    s32, s64 = a.success.values, b.success.values
    dis = s32 != s64
    print(f"runs {s32.size}: agreement {100 * (1 - dis.mean()):.2f} %, {int(dis.sum())} disagreements; diverged "
          f"{int(a.diverged.sum())} (f32) {int(b.diverged.sum())} (f64)")
    F, P, V = a["push.force"].values, a["push.phase"].values, a["comp.variant"].values
    for v, i, j, m in zip(*np.nonzero(dis)):
        col = s64[v, :, j, m]
        edges = [k for k in range(len(col) - 1) if col[k] != col[k + 1]]
        dist = min(abs(F[i] - 0.5 * (F[k] + F[k + 1])) for k in edges) if edges else float("nan")
        print(f"  {V[v]:8s} F = {F[i]:5.1f} N, phase {P[j]:.3f}: f32 {'survives' if s32[v, i, j, m] else 'falls':8s} "
              f"f64 {'survives' if s64[v, i, j, m] else 'falls':8s} | f64 boundary {dist:.1f} N away | min margin "
              f"f32 {100 * float(a.min_margin_m.values[v, i, j, m]):+.2f} cm, "
              f"f64 {100 * float(b.min_margin_m.values[v, i, j, m]):+.2f} cm")


if __name__ == "__main__":
    main(*sys.argv[1:3])
