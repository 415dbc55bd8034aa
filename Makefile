# Every target builds or updates the local virtualenv from setup.py first; nothing is installed by hand.
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
BENCH_OUT ?= runs/bench

.PHONY: venv run quick test lint bench clean

$(STAMP): setup.py
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# The main job. Until the trainer lands this is the reward benchmark on its built-in synthetic data.
run: venv
	$(BIN)/python experiments/bench_rewards.py --json runs/bench_rewards.json

test: venv
	$(BIN)/python -m pytest -q tests

lint: venv
	$(BIN)/ruff check .

bench: venv
	mkdir -p $(BENCH_OUT)
	@for b in experiments/bench_*.py; do \
	  name=$$(basename $$b .py); echo "== $$name"; \
	  $(BIN)/python $$b --json $(BENCH_OUT)/$$name.json || exit 1; \
	done

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis .ruff_cache
