# Two entry points for a fresh machine with only Python 3.11: `make demo` and `make test`
# (`make test-quick` skips the tests marked slow).
# Both create .venv on first use; later runs reuse it (the stamp file tracks pyproject.toml).
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-quick bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test,plot,gl]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/difflight demo --out demo_out

test: $(STAMP)
	$(BIN)/ruff check difflight fitting data_synth tests examples benchmarks
	$(BIN)/python -m pytest -q -n auto --dist loadfile --durations=15

test-quick: $(STAMP)
	$(BIN)/ruff check difflight fitting data_synth tests examples benchmarks
	$(BIN)/python -m pytest -q -n auto --dist loadfile -m "not slow" --durations=10

bench: $(STAMP)
	$(BIN)/python benchmarks/bench.py

clean:
	rm -rf $(VENV) demo_out
