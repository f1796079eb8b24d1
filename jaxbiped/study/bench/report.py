"""The benchmark's records as text (``format_table``: the main table, the variants, the studies, the HLO costs)
and the ratios between the engines' rows (``add_ratios``).
"""
from __future__ import annotations

import os

from jaxbiped.study.bench.measure import FLAG_BATCH, VARIANTS


def add_ratios(records):
    """Add to each jaxbiped record (dicts, in place) its throughput against MuJoCo's and MJX's at its batch
    (``ratio``, ``ratio_per_cpu_s``, ``ratio_mjx``: None or absent without that row) and, for a variant,
    against the "package" variant (``speedup_vs_default_flags``, ``speedup_per_cpu_s_vs_default_flags``)."""
    mj = {r["batch"]: r["env_steps_per_s"] for r in records if r["engine"] == "mujoco"}
    mj_cpu = {r["batch"]: r["env_steps_per_cpu_s"] for r in records if r["engine"] == "mujoco"}
    mx = {r["batch"]: r["env_steps_per_s"] for r in records if r["engine"] == "mjx"}
    default = next((r for r in records if r["experiment"] == "variant:package"), None)
    for r in records:
        if r["engine"] == "jaxbiped" and not r["experiment"].startswith("study:"):
            r["ratio"] = r["env_steps_per_s"] / mj[r["batch"]] if r["batch"] in mj else None
            r["ratio_per_cpu_s"] = r["env_steps_per_cpu_s"] / mj_cpu[r["batch"]] if r["batch"] in mj_cpu else None
            if r["batch"] in mx:
                r["ratio_mjx"] = r["env_steps_per_s"] / mx[r["batch"]]
            if r["experiment"].startswith("variant:") and default:
                r["speedup_vs_default_flags"] = r["env_steps_per_s"] / default["env_steps_per_s"]
                r["speedup_per_cpu_s_vs_default_flags"] = r["env_steps_per_cpu_s"] / default["env_steps_per_cpu_s"]


def format_table(records):
    """The main table (engines x dtypes x batches), the variants, the studies and the HLO costs of one step,
    as text (markdown tables) of the benchmark's records (dicts, ``RECORD_FIELDS`` and more)."""
    lines = []
    loads = [r["loadavg_1m"] for r in records if r.get("loadavg_1m") is not None]
    if loads:
        lines.append(f"{os.cpu_count()} CPUs; 1-min load average during the run {min(loads):.1f}-{max(loads):.1f} "
                     "(this run's own worker counts ~1-2)")
        lines.append("")
    main = [r for r in records if r["experiment"] == "main"]
    if main:
        lines += _main_table(main)
    fl = [r for r in records if r["experiment"].startswith("variant:")]
    if fl:
        lines += _variants_table(fl)
    st = [r for r in records if r["experiment"].startswith("study:")]
    if st:
        lines += _studies_table(st)
    cost = {}
    for r in main:
        if r["engine"] == "jaxbiped" and "hlo_flops_one_step" in r:
            cost[r["dtype"]] = r
    if cost:
        lines.append("")
        lines.append("HLO cost analysis of one closed-loop step + metrics update (one env, unbatched, new state kept): "
                     + "; ".join(f"{k}: {v['hlo_flops_one_step']:.0f} flops, "
                                 f"{v.get('hlo_transcendentals_one_step', float('nan')):.0f} transcendentals"
                                 for k, v in sorted(cost.items())))
    return "\n".join(lines)


def _main_table(main):
    """The main table's lines: one row per record of ``main`` (the main experiment's records)."""
    lines = []
    with_mjx = any(r["engine"] == "mjx" for r in main)
    lines.append("| engine | dtype | batch | n_steps/call | env-steps/s (median) | best of repeats | cores busy "
                 "| env-steps per CPU-s | compile s | peak RSS MB | HLO flops/env-step | jaxbiped/mujoco "
                 "| jaxbiped/mujoco per CPU-s |" + (" jaxbiped/mjx |" if with_mjx else ""))
    lines.append("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"
                 + (" ---: |" if with_mjx else ""))
    order = {"jaxbiped": 0, "mujoco": 1, "mjx": 2}
    for r in sorted(main, key=lambda r: (r["batch"], order[r["engine"]], r["dtype"])):
        ratio = f"{r['ratio']:.2f}x" if r.get("ratio") else ""
        ratio_cpu = f"{r['ratio_per_cpu_s']:.2f}x" if r.get("ratio_per_cpu_s") else ""
        best = f"{r['env_steps_per_s_best']:.3g}" if r.get("env_steps_per_s_best") else ""
        util = f"{r['cpu_util']:.2f}" if r.get("cpu_util") else ""
        per_cpu = f"{r['env_steps_per_cpu_s']:.3g}" if r.get("env_steps_per_cpu_s") else ""
        flops = f"{r['hlo_flops_per_env_step']:.0f}" if r.get("hlo_flops_per_env_step") else ""
        lines.append(f"| {r['engine']} | {r['dtype']} | {r['batch']} | {r['n_steps']} | "
                     f"{r['env_steps_per_s']:.3g} | {best} | {util} | {per_cpu} | {r['compile_s']:.2f} | "
                     f"{r['peak_rss_mb']:.0f} | {flops} | {ratio} | {ratio_cpu} |"
                     + (f" {r['ratio_mjx']:.2f}x |" if r.get("ratio_mjx") else " |" if with_mjx else ""))
    return lines


def _variants_table(fl):
    """The variants' table's lines (a blank line and a title first): one row per variant record."""
    lines = []
    lines.append("")
    rounds = max(r.get("rounds", 1) for r in fl)
    calls = max(len(r.get("times_s", ())) for r in fl)
    lines.append(f"Variants, jaxbiped float32 batch {FLAG_BATCH} (each in its own process; {rounds} interleaved "
                 f"round(s), {calls} timed calls in all; 'package' is what sweeps run):")
    lines.append("")
    lines.append("| variant | changed | env-steps/s (median) | vs package | best of repeats | cores busy "
                 "| env-steps per CPU-s | vs package per CPU-s | compile s | HLO flops/env-step |")
    lines.append("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in fl:
        sp = r.get("speedup_vs_default_flags")
        sp_cpu = r.get("speedup_per_cpu_s_vs_default_flags")
        flops = r.get("hlo_flops_per_env_step")
        best = f"{r['env_steps_per_s_best']:.3g}" if r.get("env_steps_per_s_best") else ""
        name = r["experiment"].split(":", 1)[1]
        what = next((", ".join([f"{k}={v}" for k, v in env.items()] + [f"{k}={v}" for k, v in ch.items()])
                     for n, env, ch in VARIANTS if n == name), "")
        lines.append(f"| {name} | `{what or '-'}` | "
                     f"{r['env_steps_per_s']:.3g} | {f'{sp:.2f}x' if sp else ''} | {best} | "
                     f"{r.get('cpu_util', float('nan')):.2f} | {r.get('env_steps_per_cpu_s', float('nan')):.3g} | "
                     f"{f'{sp_cpu:.2f}x' if sp_cpu else ''} | {r['compile_s']:.2f} | "
                     f"{f'{flops:.0f}' if flops else ''} |")
    return lines


def _studies_table(st):
    """The studies' table's lines (a blank line and a title first): one row per study record."""
    lines = []
    lines.append("")
    lines.append("Studies (simulation timed apart from compile; lane compaction's lane-steps as a fraction of "
                 "full-length walks):")
    lines.append("")
    lines.append("| study | kind | walks | walks/s | simulate s | lane-steps | M lane-steps/s | compile s |")
    lines.append("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in st:
        lines.append(f"| {r['study']} | {r['study_kind']} | {r['walks']} | {r['walks_per_s']:.1f} | "
                     f"{r['simulate_s']:.1f} | {r['lane_steps_fraction']:.0%} | {r['env_steps_per_s'] / 1e6:.3f} | "
                     f"{r['compile_s']:.1f} |")
    return lines
