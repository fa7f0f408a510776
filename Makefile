# Two entry points for a fresh machine: `make demo` and `make test`. Both create .venv and
# install into it: TORCH first (the CPU build of torch 2.13.0 on these machines; never a CUDA
# build from the registry), then requirements.txt, then this package in editable mode.
PYTHON ?= python3
TORCH ?= torch==2.13.0
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# pytest-xdist workers for `make test` (the suite is bound by the single-threaded Triton
# interpreter, so one worker a core roughly halves it on two cores)
TEST_WORKERS ?= auto

.PHONY: install demo test clean

$(STAMP): setup.py pyproject.toml requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check $(TORCH) setuptools wheel
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-build-isolation --no-deps -e .
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(PY) -m aauformer demo

test: install
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist worksteal

clean:
	rm -rf $(VENV) build *.egg-info demo_output
