# Two entry points that do all set-up on a fresh machine (python3 only): `make sim`, `make test`.
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: sim test test-vcan bench

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q -e '.[test]'
	touch $(STAMP)

sim: $(STAMP)
	$(VENV)/bin/amber-hil sim --steps 10 $(ARGS)

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/python -m pytest $(ARGS)

test-vcan: $(STAMP)
	$(VENV)/bin/python -m pytest -m vcan $(ARGS)

bench: $(STAMP)
	$(VENV)/bin/amber-hil bench $(ARGS)
