# Two entry points do all the set-up on a fresh machine (they create .venv themselves):
#   make demo   - scarabd runs the emulated SCARAB in real time; scarabctl makes it walk and turn
#   make test   - the whole test suite, slow simulation tests included
# Also: make walk (a scored lockstep walk over rough terrain), make fast-test.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo walk test fast-test clean

# uv (Astral's installer, a pip package itself, bootstrapped into the venv with the venv's own
# pip) installs the same pinned set in parallel and caches its wheels: a fresh clone's set-up in
# 59 s instead of 132 s (2-core machine, loaded; 9-11 s against 36 s quiet, without compiling).
# --compile-bytecode: the .pyc files pip writes too. The venv keeps an up-to-date pip (the
# robot-install test runs `python -m pip`). INSTALLER=pip: pip alone, as before.
INSTALLER ?= uv

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
ifeq ($(INSTALLER),uv)
	$(PY) -m pip install --quiet uv
	$(VENV)/bin/uv pip install --quiet --compile-bytecode --python $(PY) --upgrade pip -e '.[sim,view,dev]' -c constraints.txt
else
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[sim,view,dev]' -c constraints.txt
endif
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
