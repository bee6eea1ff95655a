# Two commands do everything on a fresh machine: `make train` and `make test`.
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
ARGS ?=
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup train test lint bench clean

# One set-up target shared by `train` and `test`: idempotent, re-run only when the metadata changes.
setup: $(STAMP)

$(STAMP): setup.cfg pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet -e '.[test,lint,bench,vmas,sweep,triton,ray,ray-launcher]'
	touch $(STAMP)

train: setup
	OMP_NUM_THREADS=$${OMP_NUM_THREADS:-2} $(PY) train.py $(ARGS)

# One pytest-xdist worker per core (tests that share a trained run are grouped onto one worker:
# `xdist_group`), then the `solo` tests alone: a Ray cluster's workers starved by the other
# worker's training missed TorchRL's 60 s gloo rendezvous (a CI run under load). `make test
# WORKERS=0` runs the first part in this process; exit code 5 (ARGS selected none) passes.
WORKERS ?= auto
test: setup
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -n $(WORKERS) --dist loadgroup -m "not benchmark and not solo" $(ARGS) || [ $$? -eq 5 ]
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -m solo $(ARGS) || [ $$? -eq 5 ]

# ruff: pyflakes/pycodestyle rules, imports sorted, 100 columns, and the formatting (pyproject.toml).
lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: setup
	$(PY) -m pytest -q -m benchmark $(ARGS)

clean:
	rm -rf $(VENV) outputs multirun
