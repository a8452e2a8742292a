#!/usr/bin/env bash
# GPU check: the bench at the paper's configuration (32 envs x 128 steps, LSTM policy, full-size RND
# nets, LTM of 800 slots) on a machine with a CUDA JAX preinstalled but no package index.
#
# Here (a machine with PyPI), fetch the wheels the GPU machine lacks once:
#     bash experiments/gpu_check.sh --download      # -> .whl/ (Python 3.12, manylinux x86_64)
# There, from the repository root, with .whl/ carried along:
#     bash experiments/gpu_check.sh [OUT_DIR]        # -> OUT_DIR/bench.json, bench.md (default results/bench_gpu)
set -euo pipefail
cd "$(dirname "$0")/.."

# What the GPU image lacks (it has jax, flax, optax, orbax, numpy, rich, matplotlib, ...).
WHEELS="envpool==1.2.5 envpool-assets dm-env gymnasium==1.4.0 farama-notifications cloudpickle optree
        types-protobuf glfw tyro==1.0.17 docstring-parser typeguard tensorboardX==2.6.5 dm-tree"

if [[ "${1:-}" == "--download" ]]; then
    mkdir -p .whl
    for w in $WHEELS; do
        python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
            --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_24_x86_64 \
            --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64 \
            --platform any -d .whl "$w" || echo "could not fetch $w" >&2
    done
    ls -la .whl
    exit 0
fi

OUT_DIR="${1:-results/bench_gpu}"
if [[ -d .whl ]]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/farc_site .whl/*.whl
    export PYTHONPATH="/tmp/farc_site:$PWD${PYTHONPATH:+:$PYTHONPATH}"
else
    export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONUNBUFFERED=1
python3 -c "import jax; print('jax', jax.__version__, jax.devices())"
python3 -m farc_jax.cli bench --num-envs 32 --rollout-len 128 --policy lstm --full-nets --capacity 800 \
    --iterations 5 --ltm-envs 32 --out-dir "$OUT_DIR"
