"""pytest plugin of smc-hil (entry point ``pytest11``: installed with the package, no conftest).

Fixtures ``hil`` and ``sim`` are runners: ``hil.run(config=..., set={...}, duration=...)`` runs
``smc-hil hil`` and ``sim.run(scenario=..., controller=..., set=..., duration=...)`` runs
``smc-hil simulate``, each in a subprocess, and return a :class:`smc_hil.acceptance.Run`. The
criteria (``assert_converged``, ``assert_tracking``, ...) live in ``smc_hil.acceptance``, whose
asserts pytest rewrites. Options aim the same suite at another rig::

    --hil-config FILE       HIL config of hil.run() calls that name none
    --hil-bus KIND[:CHAN]   e.g. socketcan:vcan0 -> --set bus.transport=socketcan bus.channel=vcan0
    --hil-out DIR           keep the run folders there (one sub-folder per xdist worker)

Every run's key figures are recorded as JUnit properties of the test that asked for it
(``user_properties``, as ``record_property`` does); a run whose bus is absent skips the test
with the reason; the same job asked twice in a session runs once.
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.register_assert_rewrite("smc_hil.acceptance")

# imported after register_assert_rewrite, on purpose: pytest rewrites the criteria's asserts
from smc_hil import acceptance  # noqa: E402
from smc_hil.errors import UserError  # noqa: E402

_CACHE_KEY = pytest.StashKey[dict]()
_FAILED_KEY = pytest.StashKey[bool]()
#: --hil-report: which runs get their HTML report made (and recorded as a property).
REPORT_CHOICES = ("failed", "all", "none")


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("smc-hil", "smc-hil acceptance runs")
    group.addoption("--hil-config", metavar="FILE", default=None,
                    help="HIL config of hil.run() calls that name none "
                         "(default hil_configs/default.toml)")
    group.addoption("--hil-bus", metavar="KIND[:CHANNEL]", default=None,
                    help="aim every HIL run at this bus: embedded, socketcan:vcan0, "
                         "socketcan:can0, pcan:PCAN_USBBUS1, ... (bus.transport, bus.channel)")
    group.addoption("--hil-out", metavar="DIR", default=None,
                    help="folder of the run folders (default: pytest's temporary folder)")
    group.addoption("--hil-timeout", metavar="S", type=float,
                    default=acceptance.DEFAULT_TIMEOUT_S, help="wall time one job may take [s]")
    group.addoption("--hil-report", choices=REPORT_CHOICES, default="failed",
                    help="make each run's report.html (smc-hil report) after a failed test "
                         "(default), after every test, or never; recorded as property 'report'")


def pytest_configure(config: pytest.Config) -> None:
    config.stash[_CACHE_KEY] = {}
    config.addinivalue_line("markers", "realtime: judges wall-clock deadlines (needs an idle "
                                       "machine; deselect with -m 'not realtime')")
    config.addinivalue_line("markers", "xdist_group(name): tests run on one pytest-xdist worker "
                                       "under --dist loadgroup (registered here as well, for "
                                       "runs without xdist)")
    spec = config.getoption("--hil-bus")
    if spec:
        try:
            acceptance.parse_bus(spec)
        except UserError as exc:
            raise pytest.UsageError(str(exc)) from None


class RunnerFixture:
    """What the ``hil`` / ``sim`` fixtures hand a test: ``run(...)`` -> Run, recorded and
    skipped as the module doc says."""

    def __init__(self, runner: acceptance.Runner, record) -> None:
        self._runner, self._record = runner, record
        self.runs: list[acceptance.Run] = []

    @staticmethod
    def _prefix(i: int) -> str:
        """Property names of a test's first run are bare, of its later ones ``runN.``."""
        return f"run{i + 1}." if i else ""

    def finish(self, failed: bool, when: str) -> None:
        """After the test: make and record the reports ``--hil-report`` asks for."""
        if when == "none" or (when == "failed" and not failed):
            return
        for i, run in enumerate(self.runs):
            if run.exit_code != acceptance.exit_codes.USER_ERROR and "result" in run.paths:
                self._record(self._prefix(i) + "report", str(run.report()))

    @property
    def out(self) -> Path:
        return self._runner.out

    def run(self, **kwargs) -> acceptance.Run:
        try:
            absent = self._runner.needs_bus(**kwargs)
            if absent:
                pytest.skip(f"bus absent: {absent}")
            run = self._runner.run(**kwargs)
        except UserError as exc:
            pytest.fail(str(exc), pytrace=False)
        self.runs.append(run)
        for key, value in run.key_figures().items():
            self._record(self._prefix(len(self.runs) - 1) + key, value)
        return run


def _out_dir(config: pytest.Config, tmp_path_factory: pytest.TempPathFactory) -> Path:
    chosen = config.getoption("--hil-out")
    if not chosen:
        return tmp_path_factory.getbasetemp() / "hil-runs"  # per xdist worker already
    # gw0, gw1, ...: one folder each. This session's own xdist worker id, not the environment's
    # PYTEST_XDIST_WORKER: a plain session started from inside a worker inherits that variable
    worker = getattr(config, "workerinput", {}).get("workerid")
    return Path(chosen) / worker if worker else Path(chosen)


def _runner(kind: str, request: pytest.FixtureRequest, tmp_path_factory) -> acceptance.Runner:
    config = request.config
    spec = config.getoption("--hil-bus")
    return acceptance.Runner(kind, _out_dir(config, tmp_path_factory),
                             config=config.getoption("--hil-config"),
                             bus_sets=tuple(acceptance.parse_bus(spec)) if spec else (),
                             cache=config.stash[_CACHE_KEY],
                             timeout_s=config.getoption("--hil-timeout"))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call):
    report = yield
    if report.when == "call":  # the verdict the reports of --hil-report=failed wait for
        item.stash[_FAILED_KEY] = report.failed
    return report


def _fixture(kind: str, request, tmp_path_factory):
    # what pytest's record_property fixture does, without its warning under junit_family
    # xunit2 (smc-hil test moves the properties where Jenkins' schema wants them)
    def record(name: str, value) -> None:
        request.node.user_properties.append((name, value))

    fixture = RunnerFixture(_runner(kind, request, tmp_path_factory), record)
    yield fixture
    fixture.finish(request.node.stash.get(_FAILED_KEY, True),
                   request.config.getoption("--hil-report"))


@pytest.fixture
def hil(request, tmp_path_factory):
    """Runner of ``smc-hil hil`` jobs: ``hil.run(config=None, set=None, duration=None,
    scenario=None) -> Run`` (``--hil-config`` / ``--hil-bus`` apply)."""
    yield from _fixture("hil", request, tmp_path_factory)


@pytest.fixture
def sim(request, tmp_path_factory):
    """Runner of ``smc-hil simulate`` jobs: ``sim.run(scenario=..., controller=None, set=None,
    duration=None, rate=None) -> Run``."""
    yield from _fixture("simulate", request, tmp_path_factory)
