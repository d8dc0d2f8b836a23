# One-command set-up: `make run` (the main job) and `make test` (the test suite) each create the
# virtual environment in .venv and install the project into it on first use.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: run test lint bench bench-learning clean lock

# Every package, transitive ones included, at the exact version in constraints.txt (refreshed on
# purpose with `make lock`); the build backend too, which is why the build is not isolated.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet -c constraints.txt pip setuptools
	$(VENV)/bin/python -m pip install --quiet --no-build-isolation -c constraints.txt -e '.[test]'
	touch $(STAMP)

# The main job: the shipped policy (each robot on its own observation) and RRT* side by side on
# the reference swap scenario.
# A leading '-': an unsolved query exits with status 3, and RRT* should still run.
run: $(STAMP)
	-$(VENV)/bin/narrowpass plan --map narrow_passage --scenario swap --planner policy --time 60 --seed 0 \
		--plot results/plan/policy.png --gif results/plan/policy.gif
	$(VENV)/bin/narrowpass plan --map narrow_passage --scenario swap --planner rrtstar --time 5 --seed 0 \
		--plot results/plan/rrtstar.png --gif results/plan/rrtstar.gif

# Every test, the slow ones included (`pytest -m "not slow"` skips those locally); -q only here,
# not in pyproject's addopts, so the summary line is printed.
test: $(STAMP)
	$(VENV)/bin/python -m pytest -q

# The linter's rule set is in pyproject.toml ([tool.ruff]); CI runs it before the tests.
lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/env_step.py
	$(VENV)/bin/python benchmarks/planners.py
	$(VENV)/bin/python benchmarks/planners.py --large

bench-learning: $(STAMP)
	$(VENV)/bin/python benchmarks/irl_quality.py
	$(VENV)/bin/python benchmarks/learning_vs_planning.py --policy shipped=src/narrowpass/data/policy.pt

clean:
	rm -rf $(VENV) results .pytest_cache .hypothesis

# Refresh constraints.txt from the newest releases pyproject.toml admits; then `make clean test`.
lock:
	PYTHON=$(PYTHON) tools/lock.sh
