# The README's two commands: `make demo` (the main job) and `make test`.
# Both create and reuse a virtual environment in .venv and install into it what
# the project needs; re-running only reinstalls when a source file changed.

PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.knee_contact-installed
SOURCES := setup.py setup.cfg package.xml requirements.txt pyproject.toml \
           $(shell find knee_contact config resource -type f -not -name '*.pyc' 2>/dev/null)

.PHONY: demo test lint bench clean

demo: $(STAMP)
	$(VENV)/bin/knee-contact demo

test: $(STAMP)
	$(VENV)/bin/ruff check knee_contact test bench
	$(VENV)/bin/python -m pytest -q -p no:cacheprovider test

bench: $(STAMP)
	$(PY) bench/ef.py

$(PY):
	@tools/bootstrap.sh "$(PYTHON)" "$(VENV)"

$(STAMP): $(PY) $(SOURCES)
	$(PY) -m pip install --quiet --disable-pip-version-check ".[test]"
	@touch $@

clean:
	rm -rf $(VENV) build *.egg-info
