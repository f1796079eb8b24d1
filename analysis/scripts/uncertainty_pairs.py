"""Model error against the nominal model, push by push: the stores of sweeps/uncertainty.toml and its nominal
twin sweeps/uncertainty_nominal.toml (the same seed, so the same pushes: asserted on the stored jitter).

    jaxbiped sweep sweeps/uncertainty.toml --out out/uncertainty.zarr
    jaxbiped sweep sweeps/uncertainty_nominal.toml --out out/uncertainty_nominal.zarr
    python analysis/scripts/uncertainty_pairs.py out/uncertainty.zarr out/uncertainty_nominal.zarr

Prints, per compensator variant, each model's success with its Wilson 95 % interval, and the paired change
(exact McNemar on the pushes survived under one model only); then each variant against none under model error.
"""
import sys

import numpy as np
import xarray as xr

from jaxbiped.study import stats


def main(err_path, nom_path):
    err, nom = xr.open_zarr(err_path), xr.open_zarr(nom_path)
    for j in ("jitter_push.force", "jitter_push.phase"):
        np.testing.assert_array_equal(err[j].values, nom[j].values, err_msg=f"{j}: not the same pushes")
    variants = [str(v) for v in err["comp.variant"].values]
    ok = {}
    for v in variants:
        rows = []
        for label, ds in (("nominal", nom), ("model error", err)):
            s = ds.sel({"comp.variant": v})
            succ, div = s["success"].values.astype(bool).ravel(), s["diverged"].values.astype(bool).ravel()
            ok[(v, label)] = succ
            k, n = stats.cell_counts(succ, div)
            _, lo, hi = stats.wilson(k, n)
            rows.append(f"{label} {100 * k / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}] (n = {n})")
        lost, won, p = stats.mcnemar(ok[(v, "nominal")], ok[(v, "model error")])
        print(f"{v}: {rows[0]} -> {rows[1]}; under model error {won} pushes won, {lost} lost, exact McNemar "
              f"p = {float(p):.2g}")
    for v in variants[1:]:
        lost, won, p = stats.mcnemar(ok[(variants[0], "model error")], ok[(v, "model error")])
        print(f"{v} vs {variants[0]} under model error: {won} pushes survived only with {v}, {lost} only with "
              f"{variants[0]}; exact McNemar p = {float(p):.2g}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python analysis/scripts/uncertainty_pairs.py UNCERTAINTY_STORE NOMINAL_STORE")
    main(sys.argv[1], sys.argv[2])
