# kipode: two commands do all the set-up.
#   make lab   - create .venv, install everything, start JupyterLab on notebooks/
#   make test  - the same set-up, then lint, unit tests, notebooks (nbval) and the browser test, in quick mode
#   make lessons - the lessons re-executed at full size under nbval (what their committed outputs show)
#
# Extra JupyterLab flags:  make lab LAB_ARGS="--no-browser --port 8899"
# Extra pytest flags:      make test PYTEST_ARGS="-x -k so3"   (and make lessons PYTEST_ARGS="-k 07")
# Test processes:          make test TEST_WORKERS=4            (pytest-xdist; 0 runs in this process)

SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.kipode-installed
# The CPU build of PyTorch. Installed first, and only when the venv has no torch yet,
# so a torch you installed yourself (e.g. a CUDA build) is kept.
TORCH_SPEC ?= torch==2.13.0
LAB_ARGS ?=
PYTEST_ARGS ?=
# Two test processes (pytest-xdist), one notebook or test file each at a time (--dist loadfile keeps a
# notebook's cells in order on one kernel): on two cores the suite takes about 5 1/2 minutes instead of 9,
# since much of it waits on kernels, JupyterLab and subprocesses rather than computing.
TEST_WORKERS ?= 2
# JupyterLab refuses to run as root without --allow-root (CI and these machines run as root).
ROOT_FLAG := $(shell [ "$$(id -u)" = 0 ] && echo --allow-root)

.PHONY: lab test lessons venv browser clean

# JupyterLab's settings for this venv: no news pop-up and no update check (both would fetch a website).
LAB_OVERRIDES := $(VENV)/share/jupyter/lab/settings/overrides.json

venv: $(STAMP) $(LAB_OVERRIDES)

$(LAB_OVERRIDES): Makefile | $(STAMP)
	@mkdir -p $(dir $@)
	@printf '%s\n' '{"@jupyterlab/apputils-extension:notification": {"fetchNews": "false", "checkForUpdates": false}}' > $@

$(STAMP): requirements.txt pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --progress-bar off "$(TORCH_SPEC)"
	$(PY) -m pip install --progress-bar off -r requirements.txt
	$(PY) -m pip install --progress-bar off --no-deps --no-build-isolation -e .
	@touch $(STAMP)

# Debian's chromium for the browser test (tests/test_browser.py); Playwright drives it.
browser:
	@bash .ci/ensure-chromium

lab: export OMP_WAIT_POLICY ?= PASSIVE
lab: $(STAMP) $(LAB_OVERRIDES)
	$(VENV)/bin/jupyter lab --notebook-dir=notebooks $(ROOT_FLAG) $(LAB_ARGS)

# OpenMP threads that spin while waiting make torch 30-50x slower when the 2 cores are shared
# (pytest, notebook kernels, JupyterLab): let them sleep instead (the lab target sets it too).
test: export OMP_WAIT_POLICY ?= PASSIVE
# Tests and notebooks time no kernels: the eager likelihood kernel spares each process (each notebook
# kernel) a compile of tens of seconds. A test that checks the compiled path passes compile=True.
test: export KIPODE_COMPILE ?= 0
# Quick mode (as under CI=true): small sweeps, fewer crops, coarser pictures; `make lessons` runs the full size.
test: export KIPODE_QUICK ?= 1
test: $(STAMP) $(LAB_OVERRIDES) browser
	$(PY) -m ruff check kipode tests benchmarks
	$(PY) -m pytest -n $(TEST_WORKERS) --dist loadfile $(PYTEST_ARGS)

# The lessons at full size (KIPODE_QUICK=0): every notebook re-executed under nbval, as its committed
# outputs were made. Slow (notebook 07 alone takes minutes on two cores); `make test` stays quick.
lessons: export OMP_WAIT_POLICY ?= PASSIVE
lessons: export KIPODE_COMPILE ?= 0
lessons: export KIPODE_QUICK = 0
lessons: $(STAMP)
	$(PY) -m pytest notebooks $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) build .pytest_cache
