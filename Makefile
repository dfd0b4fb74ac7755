# Two commands for a new user (see README): `make demo` and `make test`.
# Each bootstraps .venv from pyproject.toml on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= runs/demo
DEMO_ARGS ?=

.PHONY: demo test test-fast test-random lint bench fmus mutation clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test,vm]'
	touch $(STAMP)

## demo: closed-loop HIL run on the embedded CAN transport; plots and metrics in $(OUT)/
demo: $(STAMP)
	$(BIN)/smc-hil hil --out $(OUT) $(DEMO_ARGS)
	@echo "results: $(OUT)/metrics.json  $(OUT)/figures/  $(OUT)/result.csv"

## test: the whole test suite (vcan tests run in a QEMU VM where the kernel lacks vcan), on
## TEST_WORKERS pytest-xdist workers, a test file each at a time (module fixtures stay whole);
## the VM's file is collected first, so one worker boots it while the other runs the rest. The
## files marked serial (wall-clock waits, kills mid-run) run after that, alone.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile -m "not serial"
	$(BIN)/python -m pytest -m serial

## test-fast: the unit and contract tiers (pure code, in-process protocol and FMU contracts), on
## TEST_WORKERS pytest-xdist workers (as make test; TEST_WORKERS=1 for one)
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) tests/unit tests/contract

## test-random: `make test` in a random order that SEED=N repeats (pytest-random-order, one global
## bucket; --dist loadfile then keeps a file's tests on one worker, in their shuffled order, and
## --no-loadscope-reorder hands out the files in the order their first test drew, not largest
## first). TESTS narrows it (tests/system).
SEED  ?= 1
TESTS ?= tests
RANDOM_ORDER = -p random_order --random-order-bucket=global --random-order-seed=$(SEED)
test-random: $(STAMP)
	$(BIN)/python -m pytest $(TESTS) $(RANDOM_ORDER) -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder \
		-m "not serial" || [ $$? -eq 5 ]  # 5: pytest found no such test under $(TESTS)
	$(BIN)/python -m pytest $(TESTS) $(RANDOM_ORDER) -m serial || [ $$? -eq 5 ]

## lint: ruff, the layer contracts (import-linter) and mypy on the public API; CI runs it first
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports
	$(BIN)/mypy

## bench: every benchmarks/bench_*.py but the 30-minute soak (bench_soak.py), each to the end;
## exits 1 if any exited non-zero (bench_hil_realtime.py does when it prints a MISSED target)
BENCHES := $(filter-out benchmarks/bench_soak.py,$(sort $(wildcard benchmarks/bench_*.py)))
bench: $(STAMP)
	@failed=""; for b in $(BENCHES); do echo "== $$b"; \
		$(BIN)/python $$b || failed="$$failed $$b"; done; \
	if [ -n "$$failed" ]; then echo "bench: failed or missed a target:$$failed"; exit 1; fi

fmus: $(STAMP)
	$(BIN)/smc-hil build-fmu --out build/fmus

## mutation: mutmut score of controller/, sync policy, E2E and codec, each file against the fast
## unit tests that cover it (pytest arguments MUT_ARGS_<group>). mutmut 2 rewrites sources in
## place, so it mutates a copy in $(MUT_DIR), never the checkout; one mutant at a time. Its cache stays there: a rerun
## re-tests only the survivors of unchanged lines. scenario.py (540 mutants, mostly schema
## entries; tested by test_scenario_load.py) is left out unless MUT_GROUPS includes scenario.
MUT_DIR    ?= /tmp/smc-hil-mutation
MUT_GROUPS ?= laws suboptimal conditions references linear models sync_policy e2e codec
# without tests/conftest.py (its fixtures import the whole bridge): 2-3x faster per mutant
NOCONF := --noconftest
MUT_PATHS_laws        := controller/laws.py
MUT_ARGS_laws         := $(NOCONF) tests/unit/test_controller_laws.py tests/unit/test_controller_mutants.py
MUT_PATHS_suboptimal  := controller/suboptimal.py
MUT_ARGS_suboptimal   := $(NOCONF) tests/unit/test_controller_suboptimal.py tests/unit/test_controller_mutants.py
MUT_PATHS_conditions  := controller/conditions.py
MUT_ARGS_conditions   := $(NOCONF) tests/unit/test_controller_conditions.py tests/unit/test_controller_mutants.py
MUT_PATHS_references  := controller/references.py
MUT_ARGS_references   := $(NOCONF) tests/unit/test_controller_references.py tests/unit/test_controller_mutants.py
MUT_PATHS_linear      := controller/linear.py
MUT_ARGS_linear       := $(NOCONF) tests/unit/test_controller_linear.py
MUT_PATHS_models      := controller/bounds.py,controller/cartesian.py,controller/friction1d.py
MUT_ARGS_models       := $(NOCONF) tests/unit/test_scenario_load.py tests/unit/test_controller_mutants.py
MUT_PATHS_scenario    := bridge/config/scenario.py
MUT_ARGS_scenario     := $(NOCONF) tests/unit/test_scenario_load.py
MUT_PATHS_sync_policy := bridge/core/sync_policy.py
MUT_ARGS_sync_policy  := $(NOCONF) tests/unit/test_sync_policy.py
MUT_PATHS_e2e         := bridge/can/e2e.py
MUT_ARGS_e2e          := tests/unit/test_e2e.py
MUT_PATHS_codec       := bridge/can/codec.py
MUT_ARGS_codec        := tests/unit/test_codec.py tests/unit/test_e2e.py tests/unit/test_codec_mutants.py
MUTMUT := $(abspath $(BIN))/mutmut
# $(1) group. mutmut 2 counts only runner status 1 as "killed": pytest's 2 (a mutant that breaks
# the import) would pass for a survivor, hence "|| exit 1". mutmut's own exit status is a bit
# set, bit 0 = fatal error (2, 4, 8: survivors, timeouts, suspicious).
MUT_RUN = { $(MUTMUT) run --tests-dir tests/ --paths-to-mutate $(MUT_PATHS_$(1)) \
            --runner "sh -c '$(abspath $(BIN))/python -m pytest -x -q -p no:cacheprovider \
            $(MUT_ARGS_$(1)) || exit 1'" > mutmut-$(1).log; [ $$(( $$? & 1 )) -eq 0 ]; }
define MUT_SCORE
# score = killed / tested per file; a timeout counts as a survivor (under load it may be one)
import collections, sqlite3
rows = sqlite3.connect(".mutmut-cache").execute(
    "select f.filename, m.status from Mutant m join Line l on m.line = l.id"
    " join SourceFile f on l.sourcefile = f.id")
n = collections.defaultdict(collections.Counter)
for name, status in rows:
    n[name][status] += 1
    n["total"][status] += 1
for name in sorted(n, key=lambda k: (k == "total", k)):
    c = n[name]
    killed, tested = c["ok_killed"] + c["ok_suspicious"], sum(c.values()) - c["untested"]
    print(f"{name:26} killed {killed:4d} of {tested:4d} tested  score {100 * killed / max(tested, 1):5.1f} %"
          f"  survived {c['bad_survived']}  timeout {c['bad_timeout']}  untested {c['untested']}")
endef
export MUT_SCORE

mutation: $(STAMP)
	$(BIN)/python -c "import mutmut" 2>/dev/null || $(BIN)/pip install --quiet 'mutmut>=2.4,<3'
	mkdir -p $(MUT_DIR) && tar -c --exclude=./.venv --exclude=./.git --exclude=./runs \
	    --exclude=./build --exclude='__pycache__' . | tar -x -C $(MUT_DIR)
	cd $(MUT_DIR) && $(foreach g,$(MUT_GROUPS),$(call MUT_RUN,$(g)) &&) true
	cd $(MUT_DIR) && $(abspath $(BIN))/python -c "$$MUT_SCORE"
	@echo "survivors: cd $(MUT_DIR) && $(MUTMUT) results; $(MUTMUT) show ID"

clean:
	rm -rf build runs .pytest_cache
