#!/usr/bin/env bash
# The GPU records in one run on a GPU machine (docs/performance.md section 13 says what each step is for).
#
#   on a machine with network access, once:  bash analysis/scripts/gpu_run.sh --wheels
#       downloads into .whl/ (git-ignored) the Python 3.12 wheels that a JAX-with-CUDA image typically lacks:
#       MuJoCo, MJX, zarr and their own needs (~38 MiB; such an image has JAX with CUDA, numpy, scipy, optax,
#       matplotlib, xarray, filelock, etils, absl-py, pyyaml);
#   on the GPU machine, with .whl/ beside the checkout:  bash analysis/scripts/gpu_run.sh   (9.5 minutes at most)
#       installs the wheels into /tmp/site and runs the package from this checkout with the machine's own JAX
#       (pyproject pins jax < 0.11; a newer JAX is used as it is, so `pip install -e .` is not used there), then:
#       1. the benchmark at batches 4096, 16384 and 65536 in float32, with the MJX row and MuJoCo's C rollout
#          on the machine's CPU cores ($OUT/bench-gpu.json, .txt, .log);
#       2. the default map, cold (no compilation cache), with its summary and the stability map
#          ($OUT/default-map-gpu.txt, stability_map.png);
#       3. the benchmark's float64 row at batch 16384, if time is left ($OUT/bench-gpu-f64.json, .txt).
#       Each step has its own time limit, so that the earlier records come back if a later step runs long.
#   Name the records by what they are, the date and the machine (analysis/benchmarks/README.md).
set -uo pipefail
cd "$(dirname "$0")/../.."

if [ "${1:-}" = "--wheels" ]; then
    mkdir -p .whl
    for p in mujoco==4.1.0 mujoco-core==4.1.0 mujoco-studio==4.1.0 mujoco-mjx==4.1.0 glfw pyopengl trimesh \
             zarr==3.1.6 numcodecs==0.16.6 donfig google-crc32c; do
        python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
            --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
            --platform manylinux2014_x86_64 --platform any -d .whl "$p" || exit 1
    done
    du -sh .whl
    exit 0
fi

# (a dry run on a CPU, without .whl/: PY=.venv/bin/python OUT=/tmp/x BATCHES=64 F64_BATCH=64 bash analysis/scripts/gpu_run.sh)
OUT=${OUT:-/tmp/gpu-out}
PY=${PY:-python3}
BATCHES=${BATCHES:-4096,16384,65536}
F64_BATCH=${F64_BATCH:-16384}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl
if [ -d .whl ]; then
    $PY -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whl/*.whl \
        || { echo "wheel install failed"; exit 1; }
fi
export PYTHONPATH=/tmp/site:$PWD
{
    date -u
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
    $PY -c "import jax, jaxlib, mujoco, numpy; print('jax', jax.__version__, 'jaxlib', jaxlib.__version__,
'mujoco', mujoco.__version__, 'numpy', numpy.__version__); print(jax.devices())"
    lscpu | grep -E "Model name|^CPU\(s\)"
} > "$OUT/env.txt" 2>&1
cat "$OUT/env.txt"

# 1. throughput against MJX on the GPU and MuJoCo on the CPU cores
timeout 300 $PY -m jaxbiped bench --batches "$BATCHES" --dtypes float32 --no-flags --studies none --mjx \
    --json "$OUT/bench-gpu.json" > "$OUT/bench-gpu.txt" 2> "$OUT/bench-gpu.log"
echo "bench rc=$?"; cat "$OUT/bench-gpu.txt"; tail -5 "$OUT/bench-gpu.log"

# 2. the default map, cold
rm -rf /tmp/map /tmp/empty-cache && mkdir -p /tmp/map
start=$(date +%s)
JAXBIPED_CACHE_DIR=/tmp/empty-cache timeout 150 $PY -m jaxbiped sweep sweeps/default.toml --out /tmp/map/default.zarr \
    > "$OUT/default-map-gpu.txt" 2>&1
rc=$?
echo "wall $(( $(date +%s) - start )) s, rc=$rc" >> "$OUT/default-map-gpu.txt"
cat "$OUT/default-map-gpu.txt" | tail -25
cp /tmp/map/stability_map.png "$OUT/" 2>/dev/null || true

# 3. float64, one batch
timeout 100 $PY -m jaxbiped bench --batches "$F64_BATCH" --dtypes float64 --no-flags --studies none \
    --json "$OUT/bench-gpu-f64.json" > "$OUT/bench-gpu-f64.txt" 2>> "$OUT/bench-gpu.log"
echo "bench float64 rc=$?"; cat "$OUT/bench-gpu-f64.txt"
