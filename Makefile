# The two commands a fresh machine needs: `make demo` and `make test` (both set up .venv first).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
MPX := $(VENV)/bin/mpx
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench
setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first and pinned: the CPU wheel on these machines (an unpinned torch pulls a CUDA build)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(MPX) demo

test: setup
	$(PY) -m pytest -q

bench: setup
	$(MPX) bench --json bench.json
