# farc_jax: every target creates the virtual environment on demand.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

GAME   ?= Riverraid
METHOD ?= far
PRESET ?= small
STEPS  ?= 1000000
ARGS   ?=
SPEC   ?= experiments/sweeps/smoke.toml
RUNS   ?= runs/smoke
GAMMA  ?= 0.9995
RUN    ?=
SUITE  ?= minigrid atari

.PHONY: install install-cuda gpu-check test test-fast slurm-test gpu-wheels video toy toy-bench rooms bench bench-ltm sweep report atari learning minatar minigrid minigrid-fig3 minigrid-far shift heterogeneity probe clean

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

# Test processes: each test runs single-threaded XLA (farc_jax/__init__.py), so the default JOBS=2
# pytest-xdist workers use both cores of a 2-core box. Whole files go to one worker (--dist
# loadfile): a module's fixtures are built once; the workers share one compilation cache
# (tests/conftest.py). The files go out longest first (tests/file_seconds.json, kept by
# experiments/test_durations.py), not in xdist's order of most tests first. JOBS=0 runs the tests in
# this process.
JOBS   ?= 2
XDIST  := $(if $(filter 0,$(JOBS)),,-n $(JOBS) --dist loadfile --no-loadscope-reorder)

test: $(STAMP)
	@start=$$(date +%s); $(PY) -m pytest tests -m "not slurm" $(XDIST) $(ARGS); rc=$$?; \
	echo "test: $$(( $$(date +%s) - start )) s"; exit $$rc

# The sweep launcher against a live one-node SLURM cluster (experiments/slurm/cluster.sh: needs
# root; installs slurm-wlm, munge and mariadb when missing), brought up here and stopped after.
SLURM_DIR ?= /tmp/farc-slurm
slurm-test: $(STAMP)
	@start=$$(date +%s); export FARC_SLURM_DIR=$(SLURM_DIR); \
	experiments/slurm/cluster.sh up --accounting >/dev/null || exit 1; \
	SLURM_CONF=$(SLURM_DIR)/slurm.conf $(PY) -m pytest tests/test_slurm.py -m slurm -s $(ARGS); rc=$$?; \
	experiments/slurm/cluster.sh down; echo "slurm-test: $$(( $$(date +%s) - start )) s"; exit $$rc

# The core unit tests (ppo, rnd, stats, ltm, far and its reference, counts, config, nets, report
# statistics, layout): every test not marked `slow`.
test-fast: $(STAMP)
	@start=$$(date +%s); $(PY) -m pytest tests -m "not slow" $(XDIST) $(ARGS); rc=$$?; \
	echo "test-fast: $$(( $$(date +%s) - start )) s"; exit $$rc

video: $(STAMP)
	$(PY) -m farc_jax.cli video $(RUN) $(ARGS)

gpu-wheels: $(STAMP)
	$(PY) experiments/gpu_wheels.py --dest .whl

# A CUDA build of jaxlib beside the pinned versions (docs/gpu.md): the one install step that differs
# on a machine with an NVIDIA GPU. CUDA=cuda13 for CUDA 13 drivers.
CUDA   ?= cuda12
install-cuda: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt "jax[$(CUDA)]"
	$(PY) -c "import jax; print('jax', jax.__version__, 'backend', jax.default_backend(), jax.devices())"

# The GPU check (experiments/gpu_check.sh) with this checkout's .venv: results/gpu_check/summary.md.
gpu-check: $(STAMP)
	FARC_PYTHON=$(PY) bash experiments/gpu_check.sh $(ARGS)

toy: $(STAMP)
	$(PY) -m farc_jax.cli toy --steps $(STEPS) $(ARGS)

toy-bench: $(STAMP)
	$(PY) -m farc_jax.cli toy --steps 1000000 --bench $(ARGS)

rooms: $(STAMP)
	$(PY) -m farc_jax.cli rooms $(ARGS)

bench: $(STAMP)
	$(PY) -m farc_jax.cli bench $(ARGS)

bench-ltm: $(STAMP)
	$(PY) -m farc_jax.cli bench-ltm $(ARGS)

sweep: $(STAMP)
	$(PY) -m farc_jax.cli sweep $(SPEC) $(ARGS)

report: $(STAMP)
	$(PY) -m farc_jax.cli report $(RUNS) $(if $(wildcard results/heterogeneity/heterogeneity.csv),--heterogeneity results/heterogeneity/heterogeneity.csv) $(ARGS)

atari: $(STAMP)
	$(PY) -m farc_jax.cli train --preset $(PRESET) --env.game $(GAME) --method $(METHOD) $(ARGS)

# farc's side of the Breakout comparison with CleanRL (docs/learning.md) at about 10 minutes of a
# 2-core box: one seed of the cleanrl-ppo preset for 250k agent steps (annealed as the 10M-step run),
# then its returns every 50k steps beside the docs' three seeds (results/learning/check.md).
LEARNING_DIR ?= runs/learning
learning: $(STAMP)
	$(PY) -m farc_jax.cli train --preset cleanrl-ppo --total-frames 1000000 --run-dir $(LEARNING_DIR) --name breakout_ppo_check $(ARGS)
	$(PY) experiments/learning/compare.py --farc $(LEARNING_DIR)/breakout_ppo_check --cleanrl docs/learning/none \
		--reference docs/learning/breakout_ppo_returns.csv --name check --out results/learning --steps 250000 --every 50000

minigrid: $(STAMP)
	$(PY) -m farc_jax.cli minigrid --gamma $(GAMMA) $(ARGS)

minigrid-fig3: $(STAMP)
	$(PY) -m farc_jax.cli minigrid --fig3 $(ARGS)

minigrid-far: $(STAMP)
	$(PY) -m farc_jax.cli minigrid-far $(ARGS)

# PPO vs RND vs FAR on MinAtar (docs/minatar.md): 5 seeds x 3M steps on Breakout and SpaceInvaders.
minatar: $(STAMP)
	$(PY) -m farc_jax.cli minatar $(ARGS)

shift: $(STAMP)
	for s in $(SUITE); do $(PY) -m farc_jax.cli shift --suite $$s $(ARGS) || exit 1; done

heterogeneity: $(STAMP)
	$(PY) -m farc_jax.cli heterogeneity $(ARGS)

probe: $(STAMP)
	$(PY) -m farc_jax.cli probe $(RUN) $(ARGS)

clean:
	rm -rf $(VENV) *.egg-info .pytest_cache .hypothesis
