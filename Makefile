# Every target builds or updates the local virtualenv from setup.py first; nothing is installed by hand.
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
BENCH_OUT ?= runs/bench

.PHONY: venv runtime tune baseline run run-paper quick base test test-fast lint bench eval-quick reproduce report archive restore clean gpu-check

RUN_STAMP := $(VENV)/.runtime-stamp

# The library and its runtime dependencies only (no torch, pytest, ruff): what the jobs below need.
$(RUN_STAMP): setup.py
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q -e .
	touch $(RUN_STAMP)

# Plus the test extras (torch as the parity oracle, pytest, hypothesis, xdist, ruff).
$(STAMP): setup.py
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP) $(RUN_STAMP)

venv: $(STAMP)

runtime: $(RUN_STAMP)

# The main job: the stand-in workflow (workflows/standin.py) from the shipped base (assets/base_standin,
# `make base`): simulator data -> GRPO -> held-out before/after (runs/standin_base/results.json).
# `make run-paper` is the earlier main job: a random stand-in with the paper's prompts -> SFT warm start ->
# GRPO. `make quick` is a few-minute smoke run. GRPO alone on any trainer config is experiments/grpo.py.
run: runtime
	$(BIN)/python experiments/standin.py --config=configs/standin.py:base --workdir=runs/standin_base

run-paper: runtime
	$(BIN)/python experiments/standin.py --config=configs/standin.py --workdir=runs/standin

quick: runtime
	$(BIN)/python experiments/standin.py --config=configs/standin.py:quick --workdir=runs/standin_quick

# Base pretraining (workflows/base.py, configs/base.py): a simulator corpus → a stand-in that can see, copied
# to assets/base_standin (committed; configs/standin.py starts from it). Reuses runs/base/<fingerprint>.
base: runtime
	$(BIN)/python experiments/base.py --config=configs/base.py --root=runs/base --ship=assets/base_standin

# The evaluation runner with the oracle reference agent on every built-in suite (a smoke run).
eval-quick: runtime
	$(BIN)/python experiments/evaluate.py --config=configs/eval_standin.py:quick --policy=oracle --out=runs/eval_quick

# The whole suite (slow and end-to-end tests included), one test file per worker on every core (pytest-xdist;
# a module's fixtures are built once); `make test-fast` leaves out the tests marked slow or e2e (pytest.ini).
test: venv
	PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest -q -n auto --dist loadgroup --durations=25 tests

test-fast: venv
	PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest -q -n auto --dist loadgroup -m "not slow and not e2e" tests

lint: venv
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# Every bench in its default setting, then the GRPO-step and rollout benches in issue 14's science baseline
# setting (configs/standin.py:base; experiments/bench_common.py) as <name>_science.json. BENCH_LIBS are
# modules the benches import, not benches.
BENCH_LIBS := experiments/bench_common.py experiments/bench_trl.py
BENCH_SCIENCE := bench_grpo_step bench_rollout
bench: venv
	mkdir -p $(BENCH_OUT)
	@for b in $(filter-out $(BENCH_LIBS),$(wildcard experiments/bench_*.py)); do \
	  name=$$(basename $$b .py); echo "== $$name"; \
	  $(BIN)/python $$b --json $(BENCH_OUT)/$$name.json || exit 1; \
	done
	@for name in $(BENCH_SCIENCE); do \
	  echo "== $$name --setting=science"; \
	  $(BIN)/python experiments/$$name.py --setting=science --json $(BENCH_OUT)/$${name}_science.json || exit 1; \
	done

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis .ruff_cache

# The reproduction sweeps on issue 13's regime (configs/sweeps.py:base: GRPO 800 steps from the shipped base,
# the baseline's preparation and held-out set; WORKSPACE.md "Reproduction report"), resumable (rerun to
# continue): every family at DATA_SEEDS seeds first, then the reward-design families up to REWARD_SEEDS. The
# root is the baseline study's, so the baseline runs (make baseline, 5 seeds) are every family's twin. Power
# (paired seed sd of a difference, measured on dynamic_sampling: 0.0084 mean reward, 0.0275 grounding): 4
# seeds reach issue 13's 0.02 mean-reward MDE; the 3-point grounding MDE needs ≈ 9 (REWARD_SEEDS=9). Cost:
# ≈ 408 s of the 2-core machine per run (2026-12-24, two jobs), 12 reward-design variants × 4 seeds + 8
# data variants × 2 seeds ≈ 7 h; the report states each claim's MDE.
SWEEP_ROOT ?= runs/sweeps_base
SWEEP_JOBS ?= 2
REPRO_CONFIG ?= configs/sweeps.py:base
REWARD_FAMILIES ?= theta_d theta_h reward_mode threshold lambdas
DATA_FAMILIES ?= data_ratio domains data_usage reward_components
SWEEP_FAMILIES ?= $(REWARD_FAMILIES) $(DATA_FAMILIES)
REWARD_SEEDS ?= 4
DATA_SEEDS ?= 2
REPORT_METRICS ?= heldout/mean_reward,heldout/grounding_success_rate,heldout/step_success_rate,heldout/mean_distance,heldout/sampled/mean_reward,heldout/mean_reward/gui,heldout/mean_reward/embodied,train/reward/total_mean
reproduce: runtime
	for s in $(SWEEP_FAMILIES); do \
	  $(BIN)/python experiments/sweep.py --config=$(REPRO_CONFIG) --sweep=$$s --root=$(SWEEP_ROOT) \
	    --seeds=$(DATA_SEEDS) --jobs=$(SWEEP_JOBS) --archive=$(ARCHIVE_DIR) || exit 1; done
	for s in $(REWARD_FAMILIES); do \
	  $(BIN)/python experiments/sweep.py --config=$(REPRO_CONFIG) --sweep=$$s --root=$(SWEEP_ROOT) \
	    --seeds=$(REWARD_SEEDS) --jobs=$(SWEEP_JOBS) --archive=$(ARCHIVE_DIR) || exit 1; done
	$(MAKE) report

# The earlier reproduction (configs/sweeps.py:report: random stand-in, SFT warm start, 1–2 seeds), whose
# report is the history in experiments/results/*.md: `make reproduce REPRO_CONFIG=configs/sweeps.py:report
# SWEEP_ROOT=runs/sweeps`.

# Issue 13's baseline seed study (configs/sweeps.py:base, sweep_baseline): GRPO from the shipped base, BASE_SEEDS
# seeds, one shared preparation (≥ 1,000 held-out step samples per domain family, the base evaluated once);
# resumable. The report of its root carries summary.json's baseline_grounding_gain. Then issue 15's
# dynamic_sampling family on the same seeds (its plain-GRPO variant is the baseline run, reused).
BASE_SWEEP_ROOT ?= $(SWEEP_ROOT)
BASE_SEEDS ?= 5
baseline: runtime
	for s in baseline dynamic_sampling; do $(BIN)/python experiments/sweep.py --config=configs/sweeps.py:base \
	  --sweep=$$s --root=$(BASE_SWEEP_ROOT) --seeds=$(BASE_SEEDS) --jobs=$(SWEEP_JOBS) \
	  --archive=experiments/results/runs/$(notdir $(BASE_SWEEP_ROOT)) || exit 1; done
	$(BIN)/python experiments/sweep_report.py --root=$(BASE_SWEEP_ROOT) --out=$(BASE_SWEEP_ROOT)/report \
	  --metrics=$(REPORT_METRICS) --base=$(BASE_REPORT)

# The baseline's tuning (configs/sweeps.py:tune: its own train data and a 996-sample validation set, never the
# reported held-out set): the learning rate at 200 steps, then 400 and 800 steps at the chosen rate, then
# 1,600 steps and 800 with dynamic sampling (tuning_long); resumable.
TUNE_SWEEP_ROOT ?= runs/sweeps_tune
tune: runtime
	for s in tuning tuning_steps tuning_long; do $(BIN)/python experiments/sweep.py --config=configs/sweeps.py:tune --sweep=$$s \
	  --root=$(TUNE_SWEEP_ROOT) --seeds=1 --jobs=$(SWEEP_JOBS) || exit 1; done

# Finished sweep runs as committed archives (experiments/results/runs/<root name>/<sweep>/<variant>/seed_<k>.tar.gz, no checkpoints;
# workflows/sweeps/archive.py; `make reproduce` and `make baseline` rewrite them after every finished run), and
# back under SWEEP_ROOT so `make reproduce` / `make report` go on from them.
ARCHIVE_DIR ?= experiments/results/runs/$(notdir $(SWEEP_ROOT))
archive: runtime
	$(BIN)/python experiments/sweep_archive.py --root=$(SWEEP_ROOT) --out=$(ARCHIVE_DIR)

restore: runtime
	$(if $(wildcard $(ARCHIVE_DIR)),$(BIN)/python experiments/sweep_archive.py --root=$(SWEEP_ROOT) \
	  --restore=$(ARCHIVE_DIR),@echo "no archives in $(ARCHIVE_DIR)")

BASE_REPORT ?= assets/base_standin/report.json
report: runtime
	$(BIN)/python experiments/sweep_report.py --root=$(SWEEP_ROOT) --out=experiments/results \
	  --metrics=$(REPORT_METRICS) --base=$(BASE_REPORT)

# On a machine with an accelerator: parity (fp32, bf16), benches at larger shapes, the 7B memory plan against
# the device's memory; JSON in runs/gpu_check (experiments/gpu_check.sh, < 10 min).
gpu-check: venv
	PYTHON=$(BIN)/python bash experiments/gpu_check.sh runs/gpu_check
