#!/usr/bin/env bash
# GPU check, one call of at most 9 minutes on a machine with CUDA JAX preinstalled but no package
# index. Everything it writes goes under OUT_DIR (default results/gpu_check):
#   devices.txt     jax's version and devices
#   train/          2 iterations of `farc train --preset paper` on Riverraid (FAR, LTM 800), its metrics
#   bench/          `farc bench` at the paper's configuration (32 envs x 128, LSTM, full nets, LTM 800)
#   tests.txt       the test files of the code paths that differ on an accelerator (nets, LTM, FAR, RND)
#
# Here (a machine with PyPI), once:   make gpu-wheels      # -> .whl/, <= 60 MiB (experiments/gpu_wheels.py)
# There, from the repository root, with .whl/ carried along:
#     bash experiments/gpu_check.sh [OUT_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."

if [[ "${1:-}" == "--download" ]]; then  # the old spelling of `make gpu-wheels`
    exec python3 experiments/gpu_wheels.py --dest .whl
fi

OUT_DIR="${1:-results/gpu_check}"
mkdir -p "$OUT_DIR"
if [[ -d .whl ]]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/farc_site .whl/*.whl
    export PYTHONPATH="/tmp/farc_site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
else
    export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR="$OUT_DIR/.xla-cache"

python3 -c "import jax; print('jax', jax.__version__, jax.devices())" | tee "$OUT_DIR/devices.txt"
# FARC: the commands below are read by tests/test_gpu_check.py (each line from `python3 -m farc_jax.cli`).
python3 -m farc_jax.cli train --preset paper --env.game Riverraid --method far --total-frames 32768 --log-every 1 --run-dir "$OUT_DIR/train" --name paper_far 2>&1 | tee "$OUT_DIR/train.log"
tail -n 2 "$OUT_DIR/train/paper_far/metrics.jsonl"
python3 -m farc_jax.cli bench --num-envs 32 --rollout-len 128 --policy lstm --full-nets --capacity 800 --iterations 5 --ltm-envs 32 --out-dir "$OUT_DIR/bench" 2>&1 | tee "$OUT_DIR/bench.log"
python3 -m pytest -q -p no:cacheprovider tests/test_nets.py tests/test_ltm.py tests/test_far.py tests/test_rnd.py 2>&1 | tee "$OUT_DIR/tests.txt"
echo "gpu check: everything is in $OUT_DIR"
