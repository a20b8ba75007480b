# `make run`: the main job on the embedded default, a first look at the method (issue 18): one setting of
# each scheme of the paper's charging & delivery grid (main-only gamma 0.95, fixed [0.5, 0.5], eq. (10)
# with delta 7, OP-RL), 3 seeds each, at the first-look budget (200,000 env steps a run, where main-only
# and eq. (10) with delta 7 have converged near 11 deliveries), tracked in ./mlruns/, then its tables and
# figures in results/first-look/ (the reference result: results/reference-first-look/).
# The whole grid: `oprl compare baselines --budget paper` (results/delivery/ comes from that budget).
# `make test`: lint, the type check (mypy: the package, strict on the model, learners, training loop) and the fast
# tier of the test suite, on every core. Both set up .venv first, from requirements.lock.
# `make test-slow`: the end-to-end tier (tests/slow/: faults across processes, the Ray cluster and MLflow servers,
# Doom training, learnability, every committed archive rebuilt, the sweep bench, the browser check).
# tests/README.md says what lives where.
# `make lock`: re-resolve requirements.lock from pyproject.toml (+ constraints.txt) after a dependency change.
# `make fresh-clone-check`: clone HEAD into a temporary folder and run `make test` there from nothing (the venv
# and each target timed apart).
# `make browser-check`: the runs view of make run's store in a real headless browser (needs chromium).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements.lock
# Where pip and uv find the CPU torch wheel that the lock pins (torch==2.13.0+cpu). On these machines
# it lies in /opt/wheels; elsewhere pass PyTorch's CPU wheel index, e.g.
#   make test TORCH_SOURCE='--extra-index-url <PyTorch CPU index>'
TORCH_SOURCE ?= $(if $(wildcard /opt/wheels),--find-links /opt/wheels)

.PHONY: run test test-slow lint lock fresh-clone-check browser-check clean

# A new venv each time the lock changes (--clear: nothing left over from an earlier set), then exactly
# the locked set with its hashes and no resolution (--no-deps), then oprl itself, built with the
# locked setuptools (--no-build-isolation: an isolated build would fetch whatever setuptools is newest).
$(STAMP): $(LOCK) pyproject.toml
	$(PYTHON) -m venv --clear $(VENV)
	$(BIN)/pip install -q --no-deps --require-hashes $(TORCH_SOURCE) -r $(LOCK)
	$(BIN)/pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

FIRST_LOOK := --only main:gamma0.95 --only fixed:w0.5-0.5 --only dynamic:eq10-delta7 --only oprl

run: $(STAMP)
	$(BIN)/oprl compare baselines --env delivery --budget first-look $(FIRST_LOOK)
	$(BIN)/oprl table --env delivery --budget first-look --out results/first-look

# Workers: pytest-xdist, one per core; a module's fixtures (servers, a cluster, a swept store) stay on one
# worker (xdist_group marks, --dist loadgroup). A test that hangs fails alone (pytest-timeout, seconds).
PYTEST := $(BIN)/pytest -q -n auto --dist loadgroup --durations=15

test: $(STAMP)
	$(BIN)/ruff check oprl_cli envs tests
	$(BIN)/ruff format --check oprl_cli envs tests
	$(BIN)/mypy
	$(PYTEST) -m "not slow" --timeout 300

test-slow: $(STAMP)
	$(PYTEST) -m slow --timeout 900

lint: $(STAMP)
	$(BIN)/ruff check oprl_cli envs tests
	$(BIN)/mypy
	$(BIN)/ruff format --check oprl_cli envs tests

# Resolved for these machines (CPython 3.11, Linux x86_64, glibc 2.28+) with every extra, hashes of
# every file of each pinned release. The venv is rebuilt from the new lock at the next make.
lock: $(STAMP)
	$(BIN)/uv pip compile pyproject.toml --extra dev --extra ray --extra mo -c constraints.txt \
		$(TORCH_SOURCE) --python-version 3.11 --python-platform x86_64-manylinux_2_28 \
		--generate-hashes --custom-compile-command 'make lock' --quiet $(LOCK_FLAGS) -o $(LOCK)

# The check a person would do in a browser: `mlflow ui` on the store `make run` made, the printed link
# opened in headless Chromium (Debian's `chromium`), the page read; screenshot in results/browser/.
browser-check: $(STAMP)
	$(BIN)/python -m oprl_cli.ui_check --store mlruns --env delivery --screenshot results/browser/runs-view.png

# FRESH_TARGETS: what to run in the clone after its venv (default `test`; CI's pair: FRESH_TARGETS='test test-slow').
FRESH_TARGETS ?= test

fresh-clone-check:
	@rc=1; dir=$$(mktemp -d /tmp/oprl-fresh.XXXXXX) && git clone -q . $$dir/oprl && cd $$dir/oprl && \
		start=$$(date +%s) && $(MAKE) $(STAMP) && venv=$$(date +%s) && \
		for target in $(FRESH_TARGETS); do \
			t0=$$(date +%s); $(MAKE) $$target; rc=$$?; \
			echo "fresh-clone-check: make $$target exited $$rc after $$(( $$(date +%s) - t0 )) s"; \
			[ $$rc -eq 0 ] || break; \
		done; \
		echo "fresh-clone-check: a fresh clone of $$(git rev-parse --short HEAD): venv from the lock $$(( $${venv:-$$(date +%s)} - start )) s; exit $$rc"; \
		if [ $$rc -eq 0 ]; then rm -rf $$dir; else echo "fresh-clone-check: kept $$dir/oprl"; fi; exit $$rc

clean:
	rm -rf $(VENV) mlruns
