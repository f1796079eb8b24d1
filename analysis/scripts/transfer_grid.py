"""The paper's four study cases on MuJoCo's physics over a grid of contact settings (solref time constant x
friction), the package's controller closing the loop (``jaxbiped.study.transfer``; docs/results.md section 7).
Writes analysis/results/transfer-grid-<date>-<machine>.json.

Usage: python analysis/scripts/transfer_grid.py [n_processes] [machine]   (machine: a tag such as epyc-2vcpu)"""
import datetime
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

CASES = ("nominal", "push_none", "push_cubic", "push_quintic")
TIMECONSTS = (0.002, 0.005, 0.01, 0.02, 0.03)
FRICTIONS = (0.6, 0.8, 1.0)


def one(setting):
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxbiped.study import transfer

    tc, mu = setting
    rows = transfer.case_rows(CASES)
    out = []
    for name, p in rows.items():
        t0 = time.time()
        cfg, o = transfer.MujocoWalk(p, solref=(tc, 1.0), friction=mu).walk(p, 5.2)
        r = transfer.outcome_record(name, "mujoco", p, o, cfg, dict(solref_timeconst_s=tc, friction=mu,
                                                               wall_s=round(time.time() - t0, 1)))
        out.append(r)
        print(tc, mu, name, "fell" if r["fell"] else "walked", r["wall_s"], flush=True)
    return out


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    machine = sys.argv[2] if len(sys.argv) > 2 else "local"
    settings = [(tc, mu) for tc in TIMECONSTS for mu in FRICTIONS]
    with mp.get_context("spawn").Pool(n) as pool:
        recs = [r for rs in pool.map(one, settings) for r in rs]
    import mujoco

    doc = dict(date=str(datetime.date.today()), mujoco_version=mujoco.__version__, cases=CASES,
               timeconsts_s=TIMECONSTS, frictions=FRICTIONS, dampratio=1.0,
               walked_all=all(not r["fell"] for r in recs), records=recs)
    path = Path(__file__).resolve().parents[1] / "results" / f"transfer-grid-{doc['date']}-{machine}.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    print("wrote", path, "all walked:", doc["walked_all"])
