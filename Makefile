# Two commands for a new user (see README): `make demo` and `make test`.
# Each bootstraps .venv from pyproject.toml on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= runs/demo

.PHONY: demo test bench fmus mutation clean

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

## mutation: mutmut score of controller/, sync policy, E2E and codec against their fast unit tests.
## mutmut 2 rewrites sources in place, so it mutates a copy in $(MUT_DIR), never the checkout;
## one mutant at a time. Its cache stays there: a rerun re-tests only survivors of unchanged code.
MUT_DIR ?= /tmp/smc-hil-mutation
comma   := ,
MUTMUT  := $(abspath $(BIN))/mutmut
# $(1) log name, $(2) paths to mutate, $(3) test files; mutmut's exit status is a bit set, 1 = fatal
MUT_RUN  = $(MUTMUT) run --tests-dir tests/ --paths-to-mutate $(2) \
           --runner "$(abspath $(BIN))/python -m pytest -x -q -p no:cacheprovider $(3)" \
           > mutmut-$(1).log; [ $$(( $$? & 1 )) -eq 0 ]
define MUT_SCORE
import collections, xml.etree.ElementTree as ET
n, bad = collections.Counter(), collections.Counter()
for case in ET.parse("mutmut.xml").iter("testcase"):
    n[case.get("file")] += 1
    bad[case.get("file")] += case.find("failure") is not None or case.find("error") is not None
for f in sorted(n) + ["total"]:
    t, b = (sum(n.values()), sum(bad.values())) if f == "total" else (n[f], bad[f])
    print(f"{f:28} killed {t - b:4d} of {t:4d}  score {100 * (t - b) / t:5.1f} %")
endef
export MUT_SCORE

mutation: $(STAMP)
	$(BIN)/python -c "import mutmut" 2>/dev/null || $(BIN)/pip install --quiet 'mutmut>=2.4,<3'
	mkdir -p $(MUT_DIR) && tar -c --exclude=./.venv --exclude=./.git --exclude=./runs \
	    --exclude=./build --exclude='__pycache__' . | tar -x -C $(MUT_DIR)
	cd $(MUT_DIR) && $(call MUT_RUN,controller,controller/,$(wildcard tests/test_controller_*.py) tests/test_scenario_load.py)
	cd $(MUT_DIR) && $(call MUT_RUN,sync_policy,bridge/sync_policy.py,$(wildcard tests/test_sync_policy*.py))
	cd $(MUT_DIR) && $(call MUT_RUN,e2e_codec,"bridge/e2e.py$(comma)bridge/codec.py",$(wildcard tests/test_e2e*.py tests/test_codec*.py))
	cd $(MUT_DIR) && $(MUTMUT) junitxml > mutmut.xml && $(abspath $(BIN))/python -c "$$MUT_SCORE"
	@echo "survivors: cd $(MUT_DIR) && $(MUTMUT) results; $(MUTMUT) show ID"

clean:
	rm -rf build runs .pytest_cache
