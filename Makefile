# The two commands a fresh machine needs: `make demo` and `make test` (both set up .venv first).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
MPX := $(VENV)/bin/mpx
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench demo-checkpoint golden report
setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first and pinned: the CPU wheel on these machines (an unpinned torch pulls a CUDA build)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(MPX) demo
	$(MPX) report --out build/report

report: setup
	$(MPX) report --out build/report

# Two workers: CI and the reference machine have 2 cores, and most tests run one thread each.
# --dist loadfile keeps a file's tests (and its module fixtures) in one worker; exports that several files
# read are built once per session whichever worker asks first (tests/conftest.py, built_once).
# --durations lists the slowest tests: the suite must stay under 20 minutes on 2 cores (CI).
TEST_WORKERS ?= 2
test: setup
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile --durations=25

bench: setup
	$(MPX) bench --json bench.json

# Reproduces golden/checkpoints/demo.pt (fixed steps and seeds; ~35 min on one free core). The state
# file makes an interrupted run resume to the same weights.
demo-checkpoint: setup
	$(MPX) train --out golden/checkpoints/demo.pt --steps 1800 --batch-size 16 --data-seed 1 --seed 0 --sequences 200 --seconds 45 --noise 0.25 --threads 1 --state build/demo-train.state --checkpoint-every 100 --half --manifest golden/checkpoints/demo.json

# Rebuilds golden/ (sequences, expected outputs, the mixed-precision plan, MANIFEST.json) from the demo checkpoint.
golden: setup
	$(MPX) golden generate
