"""How much of the benchmark step's arithmetic XLA's CPU loop emitter recomputes (docs/performance.md section 5).

Usage: PYTHONPATH=. python analysis/scripts/hlo_recompute.py [--dtype float64] [--rows 352] [--top 25]

Compiles the benchmark's program (``jaxbiped.study.bench``: the sweep's lanes, every parameter runtime data)
for one block on one CPU device, then reads the optimized HLO of its loop body. For each kernel it counts
the weighted operations as the loop emitter runs them (a ``concatenate``, which every ``algebra.stage`` is,
emits each operand in its own loop, so an operand's producers count once per operand) and the same
operations counted once. Weights: a transcendental 10-30, a division 3, slices, broadcasts, bitcasts and
other index operations 0, everything else 1. Prints the totals and the kernels that recompute the most, each
with the package functions its operations come from (the innermost frame outside ``algebra``, ``engine``
and ``pipeline``; in the stack-frame table of ``compiled.as_text()`` a frame's parent is numbered from 1).
"""
import argparse
import collections
import os
import re
import tempfile

os.environ.setdefault("JAXBIPED_CPU_DEVICES", "1")

FREE = {"parameter", "constant", "bitcast", "get-tuple-element", "tuple", "slice", "broadcast", "reshape", "iota"}
WEIGHT = {"sine": 10, "cosine": 10, "exponential": 12, "log": 15, "divide": 3, "sqrt": 3, "rsqrt": 2,
          "atan2": 30, "power": 25, "tanh": 12}
SKIP = ("algebra.py", "elementary.py", "batching.py", "devices.py", "segments.py", "pipeline.py")


def compiled_text(dtype, rows):
    from jaxbiped.study.bench import jaxbiped_engine
    state = os.path.join(tempfile.mkdtemp(), "state.npz")
    jaxbiped_engine.warm_state_file(state, False)
    s = jaxbiped_engine.JaxbipedSession({"dtype": dtype, "state_file": state})
    args = s.inputs(rows, 50)
    return s.build(50, 1).lower(*args).compile().as_text()


def parse(text):
    lines = text.splitlines()
    sec = {name: lines.index(name) for name in ("FileNames", "FunctionNames", "FileLocations", "StackFrames")}
    end = sec["StackFrames"] + 1
    while end < len(lines) and re.match(r"\s*\d+\s", lines[end]):
        end += 1

    def table(a, b):
        return {int(m.group(1)): m.group(2) for m in (re.match(r"\s*(\d+)\s+(.*)", x) for x in lines[a + 1:b]) if m}

    def fields(s):
        return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", s)}

    files = table(sec["FileNames"], sec["FunctionNames"])
    funcs = table(sec["FunctionNames"], sec["FileLocations"])
    locs = {k: fields(v) for k, v in table(sec["FileLocations"], sec["StackFrames"]).items()}
    frames = {k: fields(v) for k, v in table(sec["StackFrames"], end).items()}

    def where(fid):
        while fid:
            lo = locs[frames[fid]["file_location_id"]]
            f = files[lo["file_name_id"]].strip('"').split("/")[-1]
            if f not in SKIP:
                return f"{f[:-3]}:{funcs[lo['function_name_id']].strip(chr(34))}"
            fid = frames[fid]["parent_frame_id"] - 1
        return "?"

    comps, cur = {}, None
    for line in lines[end:]:
        m = re.match(r"^(?:ENTRY )?%(\S+) .*\{$", line)
        if m:
            cur = m.group(1)
            comps[cur] = {}
        elif line.startswith("}"):
            cur = None
        elif cur and " = " in line:
            m = re.match(r"\s*(ROOT )?%(\S+) = \S+ ([\w-]+)\((.*)", line)
            if m:
                op, rest = m.group(3), m.group(4)
                operands = re.findall(r"%([\w.\-]+)", rest if op == "fusion" else rest.split("), ")[0])
                fid = re.search(r"stack_frame_id=(\d+)", line)
                comps[cur][m.group(2)] = (op, operands, bool(m.group(1)), line, int(fid.group(1)) if fid else 0)
    body = re.search(r"while\(.*?body=%(\S+?),", text).group(1)
    return comps, body, where


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--rows", type=int, default=352)
    ap.add_argument("--top", type=int, default=25)
    a = ap.parse_args()
    comps, body, where = parse(compiled_text(a.dtype, a.rows))

    def reach(c, name, seen, src=None):
        if name in seen or name not in comps[c]:
            return 0
        seen.add(name)
        op, operands, _, _, fid = comps[c][name]
        w = 0 if op in FREE else WEIGHT.get(op, 1)
        if src is not None and w:
            src[where(fid)] += w
        return w + sum(reach(c, o, seen, src) for o in operands)

    rows, kernels, total_once, total_emitted = [], 0, 0, 0
    for name, (op, _, _, line, _) in comps[body].items():
        if op in FREE:
            continue
        kernels += 1
        if op != "fusion":
            continue
        c = re.search(r"calls=%(\S+?)[,\s]", line + " ").group(1)
        root = next(n for n, v in comps[c].items() if v[2])
        src = collections.Counter()
        once = reach(c, root, set(), src)
        starts = comps[c][root][1] if comps[c][root][0] == "concatenate" else [root]
        emitted = sum(reach(c, s, set()) for s in starts) if comps[c][root][0] == "concatenate" else once
        total_once += once
        total_emitted += emitted
        rows.append((emitted - once, emitted, once, len(starts), name, src.most_common(2)))
    print(f"{a.dtype}, {a.rows} rows: {kernels} kernels in the loop body; weighted operations as emitted "
          f"{total_emitted}, once {total_once} ({1 - total_once / total_emitted:.0%} recomputed)")
    print("recomputed  emitted  once  leaves  kernel: from")
    for waste, emitted, once, n, name, src in sorted(rows, reverse=True)[:a.top]:
        print(f"{waste:10d} {emitted:8d} {once:5d} {n:7d}  {name}: {', '.join(f'{k} {v}' for k, v in src)}")


if __name__ == "__main__":
    main()
