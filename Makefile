# DynamicGlue: setup, training and tests. Every target sets up .venv first.
PY := .venv/bin/python
STAMP := .venv/.installed

.PHONY: setup train test test-all bench clean

setup: $(STAMP)

$(STAMP): setup.cfg pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

train: setup
	$(PY) train.py $(ARGS)

test: setup
	$(PY) -m pytest -m "not slow" -q $(ARGS)

test-all: setup
	$(PY) -m pytest -q $(ARGS)

bench: setup
	$(PY) bench.py $(ARGS)

clean:
	rm -rf .venv logs .pytest_cache
