# Two commands do everything on a fresh machine: `make demo` (the main job) and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# The AB3DMOT peer of bench/ab3dmot_peer.py has an environment of its own: its numpy pin is
# not the project's.
AB3DMOT_VENV ?= .venv-ab3dmot
AB3DMOT_STAMP := $(AB3DMOT_VENV)/.installed

.PHONY: venv demo test lint format bench clean ab3dmot-venv

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[all]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/selfsup3d demo

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: $(STAMP)
	$(PY) bench/relabel_kitti_tracking.py

$(AB3DMOT_STAMP): bench/peers/requirements-ab3dmot.txt
	test -x $(AB3DMOT_VENV)/bin/python || $(PYTHON) -m venv $(AB3DMOT_VENV)
	$(AB3DMOT_VENV)/bin/python -m pip install -q -r bench/peers/requirements-ab3dmot.txt
	touch $(AB3DMOT_STAMP)

ab3dmot-venv: $(AB3DMOT_STAMP)

clean:
	rm -rf $(VENV) $(AB3DMOT_VENV) build *.egg-info
