# `make run`: the main job on the embedded default: the paper's baseline sweep on charging & delivery
# at the quick budget (local MLflow store under ./mlruns/), then its tables and figures in
# results/quick/delivery/ (the committed results/delivery/ comes from the paper budget).
# `make test`: lint and the test suite. Both set up .venv first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned: a CPU wheel here; plain `torch` would pull a multi-GB CUDA build
	$(BIN)/pip install -q -c constraints.txt torch==2.13.0
	$(BIN)/pip install -q -c constraints.txt -e '.[dev,ray,mo]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/oprl compare baselines --env delivery --budget quick
	$(BIN)/oprl table --env delivery --budget quick --out results/quick

test: $(STAMP)
	$(BIN)/ruff check oprl_cli envs tests
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check oprl_cli envs tests
	$(BIN)/ruff format --check oprl_cli envs tests

clean:
	rm -rf $(VENV) mlruns
