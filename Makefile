# Two entry points do all the set-up on a fresh machine (they create .venv themselves):
#   make demo   - scarabd runs the emulated SCARAB in real time; scarabctl makes it walk and turn
#   make test   - the whole test suite, slow simulation tests included
# Also: make walk (a scored lockstep walk over rough terrain), make fast-test.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo walk test fast-test clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[sim,view,dev]' -c constraints.txt
	touch $(STAMP)

demo: $(STAMP)
	bash scripts/demo.sh

walk: $(STAMP)
	$(VENV)/bin/scarab walk --terrain rough --gait tripod --distance 1.0 --seed 1

# -n auto: one pytest-xdist worker per core; loadfile keeps a file's module fixtures on one worker
test: $(STAMP)
	$(PY) -m pytest -q -n auto --dist loadfile

fast-test: $(STAMP)
	$(PY) -m pytest -q -n auto --dist loadfile -m "not slow"

clean:
	rm -rf $(VENV) build *.egg-info
