"""Draw the critical-push tunings of one spec side by side (docs/results.md section 8).

    python analysis/scripts/tune_f50_compare.py OUT.png EVALUATION.json [EVALUATION.json ...]

e.g. the gradient method's and CMA-ES's evaluation.json of `jaxbiped tune sweeps/tune_f50_step_timing.toml`
(the records in analysis/results/tune-f50-step-timing-*-2026-12-25-epyc-2vcpu/)."""
import json
import sys

from jaxbiped.plots.tuning import plot_f50_methods

if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    docs = [json.load(open(p)) for p in sys.argv[2:]]
    print("wrote", plot_f50_methods(docs, sys.argv[1]))
