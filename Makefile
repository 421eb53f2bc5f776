# Two entry points do all the set-up on a fresh machine (they create .venv themselves):
#   make walk   - the simulated SCARAB walks 1 m over rough terrain (no hardware needed)
#   make test   - the whole test suite, slow simulation tests included
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: walk test fast-test clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

walk: $(STAMP)
	$(VENV)/bin/scarab walk --terrain rough --gait tripod --distance 1.0 --seed 1

test: $(STAMP)
	$(PY) -m pytest -q

fast-test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

clean:
	rm -rf $(VENV) build *.egg-info
