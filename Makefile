# Two entry points for a fresh machine with only Python 3.11: `make demo` and `make test`.
# Both create .venv on first use; later runs reuse it (the stamp file tracks pyproject.toml).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/difflight demo --out demo_out

test: $(STAMP)
	$(BIN)/ruff check difflight fitting data_synth tests examples
	$(BIN)/python -m pytest -q -n auto --dist loadfile --durations=15

bench: $(STAMP)
	$(BIN)/difflight bench

clean:
	rm -rf $(VENV) demo_out
