"""Per-kernel profile of the default map's segment program (docs/performance.md section 5).

Usage: PYTHONPATH=. python analysis/scripts/kernel_profile.py [--xla-defaults]

One device, 288 lanes, 50 steps. Prints the call's time, then the kernels that take the most time with their
instruction counts and named scopes (from the optimized HLO). --xla-defaults compiles with XLA's own options
(the MLIR fusion emitters) instead of ``engine.XLA_OPTIONS``. The times come from XLA's per-kernel trace
events, which roughly double them; compare shares, not absolute times.
"""
import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import sys
import tempfile
import time

os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_enable_xprof_traceme=true").strip()
if "--xla-defaults" in sys.argv:
    os.environ["JAXBIPED_XLA_DEFAULTS"] = "1"

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxbiped import engine, metrics, pipeline  # noqa: E402
from jaxbiped.study import runner  # noqa: E402
from jaxbiped.study.spec import load_spec, point_table  # noqa: E402


def fusions(hlo):
    """{kernel name: (instructions in its fused computation, named scope)} of the optimized HLO text."""
    comps, cur = {}, None
    for line in hlo.splitlines():
        m = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(2)
            comps[cur] = []
        elif line.startswith("}"):
            cur = None
        elif cur:
            comps[cur].append(line)
    out = {}
    for lines in comps.values():
        for line in lines:
            if " fusion(" in line:
                name = re.search(r"%([\w.\-]+) = ", line).group(1)
                called = re.search(r"calls=%?([\w.\-]+)", line).group(1)
                scope = re.search(r'op_name="([^"]*)"', line)
                out[name] = (len(comps.get(called, [])), scope.group(1).split("closed_call/")[-1] if scope else "")
    return out


def main():
    spec = load_spec("sweeps/default.toml")
    cols = point_table(spec)
    all_p = runner.check(spec, cols)
    cfg = runner.config(spec, all_p)
    piece, steps = 288, 50
    fn = engine.lanes(dataclasses.replace(cfg, n_steps=steps), cfg.n_steps, metrics.observer, 1)
    params = jax.tree_util.tree_map(np.asarray, engine.pad_rows(runner.build_params(spec, cols, slice(0, piece)),
                                                                piece))
    states = jax.vmap(lambda p: pipeline.initial_state(cfg, p))(params)
    carry = runner.fresh_carry(params, states)
    i = np.zeros(piece, np.int32)
    compiled = fn.lower(params, states, carry, i).compile()
    jax.block_until_ready(compiled(params, states, carry, i))
    t = time.perf_counter()
    jax.block_until_ready(compiled(params, states, carry, i))
    call = time.perf_counter() - t
    print(f"one call: {steps} steps x {piece} lanes in {call * 1e3:.1f} ms "
          f"({piece * steps / call / 1e6:.3f} M lane-steps/s)")
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d, create_perfetto_trace=True)
        jax.block_until_ready(compiled(params, states, carry, i))
        jax.profiler.stop_trace()
        events = json.load(gzip.open(glob.glob(f"{d}/**/*.trace.json.gz", recursive=True)[-1]))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and "fusion" in e["name"]:
            total[e["name"]] += e.get("dur", 0)
    info = fusions(compiled.as_text())
    body = sum(total.values())
    print(f"{len(info)} kernels; traced kernel time {body / steps:.0f} us per step")
    print(" us/step  share  instrs  kernel (named scope)")
    for name, us in total.most_common(25):
        n, scope = info.get(name, (0, ""))
        print(f"{us / steps:8.1f} {us / body:6.1%} {n:7d}  {name} ({scope})")


if __name__ == "__main__":
    main()
