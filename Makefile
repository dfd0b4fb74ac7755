# Two commands for a new user (see README): `make demo` and `make test`.
# Each bootstraps .venv from pyproject.toml on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= runs/demo

.PHONY: demo test bench fmus clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,vm]'
	touch $(STAMP)

## demo: closed-loop HIL run on the embedded CAN transport; plots and metrics in $(OUT)/
demo: $(STAMP)
	$(BIN)/smc-hil hil --out $(OUT)
	@echo "results: $(OUT)/metrics.json  $(OUT)/figures/  $(OUT)/result.csv"

## test: the whole test suite (vcan tests run in a QEMU VM where the kernel lacks vcan)
test: $(STAMP)
	$(BIN)/python -m pytest

## bench: the benchmarks quoted in the issue notes
bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

fmus: $(STAMP)
	$(BIN)/smc-hil build-fmu --out build/fmus

clean:
	rm -rf build runs .pytest_cache
