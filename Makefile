# One-command set-up: `make run` (the main job) and `make test` (the test suite) each create the
# virtual environment in .venv and install the project into it on first use.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: run test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(VENV)/bin/narrowpass plan --map narrow_passage --scenario swap --planner rrtstar --time 5 --seed 0 \
		--plot results/plan/path.png --gif results/plan/path.gif

test: $(STAMP)
	$(VENV)/bin/python -m pytest

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/env_step.py
	$(VENV)/bin/python benchmarks/planners.py

clean:
	rm -rf $(VENV) results .pytest_cache .hypothesis
