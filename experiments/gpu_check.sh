#!/usr/bin/env bash
# GPU check: one call of at most 9 minutes on a machine with CUDA JAX preinstalled but no package
# index (docs/gpu.md). Every step runs under its own time limit, and under what is left of the whole
# check's budget (FARC_GPU_CHECK_BUDGET_S, default 510 s); a step that fails or runs out of time is
# recorded and the check goes on. Everything goes under OUT_DIR (default results/gpu_check):
#   steps.tsv            each step: name, exit code, seconds, its limit
#   <step>.log           each step's output
#   devices              jax's version and devices
#   train_paper          2 iterations of `farc train --preset paper` on Riverraid (FAR, LTM 800): train/paper_far/
#   bench_small          `farc bench` at the small configuration (8 envs x 128, the small preset's nets,
#                        LTM 800): the env ceiling through the same custom call, ppo/rnd/far steps/s
#   bench_paper          `farc bench` at the paper's (32 envs x 128, LSTM, full nets, LTM 800)
#   multiroom            `farc train --preset minigrid` (the JAX MultiRoom, its env on the device), RND, 4 calls
#   tests                the test files of the code that differs on an accelerator
#   summary.json, summary.md   what each step saw (experiments/gpu_summary.py), the CPU box's figures
#                        beside them (docs/gpu_check/cpu_reference/summary.json); written even when steps fail
#
# Here (a machine with PyPI), once:   make gpu-wheels      # -> .whl/, <= 60 MiB (experiments/gpu_wheels.py)
# There, from the repository root, with .whl/ carried along:
#     bash experiments/gpu_check.sh [OUT_DIR]
# FARC_GPU_CHECK_STEPS="devices bench_small" runs only those steps (the summary always runs);
# FARC_GPU_CHECK_TESTS replaces the test step's pytest arguments; FARC_GPU_CHECK_FAIL="devices" makes
# that step fail on purpose (exit 3), to see the check go on past a failed step;
# FARC_GPU_CHECK_SIZE=tiny runs every step at a test-only size (TINY below: each farc command's own
# arguments, then these, the last of a repeated option winning), as tests/test_gpu_check.py does on
# the CPU, so that a step that fails there fails the suite and not the first device;
# FARC_GPU_CHECK_WHEELS (default .whl) and FARC_GPU_CHECK_SITE (default /tmp/farc_site) are where the
# install step reads the wheels and puts what it installs. The CPU reference
# (docs/gpu_check/cpu_reference/) is this script on the 2-core CPU box:
#   FARC_GPU_CHECK_STEPS="devices bench_small multiroom" FARC_GPU_CHECK_LIMIT_FACTOR=8 \
#   FARC_GPU_CHECK_BUDGET_S=3600 FARC_PYTHON=.venv/bin/python bash experiments/gpu_check.sh /tmp/cpu_reference
set -uo pipefail
cd "$(dirname "$0")/.."

if [[ "${1:-}" == "--download" ]]; then  # the old spelling of `make gpu-wheels`
    exec python3 experiments/gpu_wheels.py --dest .whl
fi

OUT_DIR="${1:-results/gpu_check}"
BUDGET_S="${FARC_GPU_CHECK_BUDGET_S:-510}"
FACTOR="${FARC_GPU_CHECK_LIMIT_FACTOR:-1}"  # every step's limit times this (the CPU reference run: 8)
STEPS="${FARC_GPU_CHECK_STEPS:-install devices train_paper bench_small bench_paper multiroom tests}"
PY="${FARC_PYTHON:-python3}"
WHEELS="${FARC_GPU_CHECK_WHEELS:-.whl}"
SITE_DIR="${FARC_GPU_CHECK_SITE:-/tmp/farc_site}"
declare -A TINY=()
if [[ "${FARC_GPU_CHECK_SIZE:-full}" == tiny ]]; then
    NETS="--env.num-envs 4 --rollout-len 8 --ppo.hidden 16 --ppo.num-minibatches 2 --ppo.num-epochs 1 --rnd.channels 4 8 8 --rnd.width 16 --rnd.init-norm-rollouts 1 --far.capacity 8"
    BENCH="--num-envs 4 --rollout-len 8 --capacity 8 --rounds 1 --iterations 1 --env-steps 8 --ltm-capacities 8 --ltm-envs 4"
    TINY[train_paper]="$NETS --total-frames 256"                           # 2 iterations of 4 envs x 8 steps
    TINY[bench_small]="$BENCH --methods ppo far --phase-methods ppo"
    TINY[bench_paper]="$BENCH --methods ppo --phase-methods --ltm-capacities"  # no phase split, no LTM sweep
    TINY[multiroom]="$NETS --env.num-levels 16 --iters-per-call 1 --total-frames 128"  # 4 calls of 32 steps
    : "${FARC_GPU_CHECK_TESTS:=tests/test_gpu_program.py -k seen_as}"
elif [[ "${FARC_GPU_CHECK_SIZE:-full}" != full ]]; then
    echo "gpu check: FARC_GPU_CHECK_SIZE must be full or tiny, got ${FARC_GPU_CHECK_SIZE}" >&2
    exit 2
fi
mkdir -p "$OUT_DIR"
: > "$OUT_DIR/steps.tsv"
START=$(date +%s)

step() {  # step NAME LIMIT_S COMMAND...: run it (if chosen) under min(LIMIT_S, the budget left); record it
    local name=$1 limit=$2 left rc t0
    shift 2
    [[ " $STEPS " == *" $name "* ]] || return 0
    limit=$(( limit * FACTOR ))
    left=$(( START + BUDGET_S - $(date +%s) ))
    (( left < limit )) && limit=$left
    if (( limit < 5 )); then
        printf '%s\t%s\t%s\t%s\n' "$name" "skipped" 0 "$limit" >> "$OUT_DIR/steps.tsv"
        echo "== $name: skipped (the check's ${BUDGET_S} s budget is spent)"
        return 0
    fi
    echo "== $name (limit ${limit} s)"
    t0=$(date +%s)
    if [[ -n "${TINY[$name]:-}" ]]; then
        # shellcheck disable=SC2206
        set -- "$@" ${TINY[$name]}
    fi
    if [[ " ${FARC_GPU_CHECK_FAIL:-} " == *" $name "* ]]; then
        set -- sh -c 'echo "planted failure (FARC_GPU_CHECK_FAIL)"; exit 3'
    fi
    timeout --kill-after=10 "$limit" "$@" > "$OUT_DIR/$name.log" 2>&1
    rc=$?
    printf '%s\t%s\t%s\t%s\n' "$name" "$rc" "$(( $(date +%s) - t0 ))" "$limit" >> "$OUT_DIR/steps.tsv"
    tail -n 3 "$OUT_DIR/$name.log"
    echo "== $name: exit $rc ($(( $(date +%s) - t0 )) s)"
}

if [[ -d "$WHEELS" ]]; then
    step install 90 "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target "$SITE_DIR" "$WHEELS"/*.whl
    export PYTHONPATH="$SITE_DIR:$PWD${PYTHONPATH:+:$PYTHONPATH}"
else
    export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
fi
export PYTHONUNBUFFERED=1
export JAX_COMPILATION_CACHE_DIR="$OUT_DIR/.xla-cache"

step devices 60 "$PY" -c "import jax, os; print('jax', jax.__version__, jax.default_backend(), jax.devices(), 'load', os.getloadavg()[0])"
# FARC: the commands below are read by tests/test_gpu_check.py (each line from `"$PY" -m farc_jax.cli`).
step train_paper 150 "$PY" -m farc_jax.cli train --preset paper --env.game Riverraid --method far --total-frames 32768 --log-every 1 --run-dir "$OUT_DIR/train" --name paper_far
step bench_small 110 "$PY" -m farc_jax.cli bench --rounds 3 --ltm-capacities 800 --ltm-envs 8 --out-dir "$OUT_DIR/bench_small"
step bench_paper 150 "$PY" -m farc_jax.cli bench --num-envs 32 --rollout-len 128 --policy lstm --full-nets --capacity 800 --rounds 2 --phase-methods ppo --ltm-capacities 800 --ltm-envs 32 --out-dir "$OUT_DIR/bench_paper"
step multiroom 90 "$PY" -m farc_jax.cli train --preset minigrid --method rnd --total-frames 65536 --log-every 1 --run-dir "$OUT_DIR/train" --name minigrid_rnd
TESTS="${FARC_GPU_CHECK_TESTS:-tests/test_gpu_program.py tests/test_envpool_xla.py tests/test_nets.py tests/test_ltm.py tests/test_far.py tests/test_rnd.py}"
# shellcheck disable=SC2086
step tests 120 "$PY" -m pytest -p no:cacheprovider $TESTS

"$PY" experiments/gpu_summary.py "$OUT_DIR"
echo "gpu check: everything is in $OUT_DIR (summary.md); $(( $(date +%s) - START )) s"
