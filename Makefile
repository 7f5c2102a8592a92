PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: train test test-fast lint bench reproduce clean

$(VENV)/.installed: setup.cfg pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[dev,sweep]"
	touch $@

train: $(VENV)/.installed
	$(PY) train.py

# Four workers on two cores: the slow tests wait on child processes (train.py, Ray trials, kills and resumes) for
# much of their time, so extra workers fill the idle core (a fresh clone: 657 tests in 6.2 min with -n 4).
test: $(VENV)/.installed
	WANDB_MODE=disabled $(PY) -m pytest -q -n 4

# The edit loop's tier, under a minute on two cores (CPU-bound, so one worker per core): every module imported, every script's --help, one tiny
# train -> evaluate (tests/test_smoke.py) and the other tests not marked slow.
test-fast: $(VENV)/.installed
	WANDB_MODE=disabled $(PY) -m pytest -q -n 2 -m "not slow"

# The reproduction study (docs/sweeps.md): 51 trials through the cpu-* curriculum presets, then docs/RESULTS.md and
# the README's results table. A fresh clone restores every trial from results/paper_presets and trains none; a
# trial not archived yet trains (docs/RESULTS.md's wall-time table gives each one's cost). Stop it any time, run it
# again and it resumes.
reproduce: $(VENV)/.installed
	$(PY) sweep.py --study paper --name paper_presets --results docs/RESULTS.md --archive results/paper_presets $$(test -f runs/paper_presets/sweep.json && echo --resume)
	$(PY) -m studies.paper.glance

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check .

# Regenerates docs/benchmarks.md: every benchmark in its own process, one torch thread (about 10 min on 2 cores).
bench: $(VENV)/.installed
	$(PY) bench/report.py

clean:
	rm -rf $(VENV) runs wandb .pytest_cache
