"""Run folders to test the tools that read them (export, report): made once per session with
the real commands, short durations. Import the fixtures in the test module that uses them."""

import pytest

from smc_hil import REPO_ROOT, exit_codes
from smc_hil.cli import main

#: (subcommand arguments) of each kind of run folder the readers must handle.
RUNS = {
    "simulate": ["simulate", "--scenario", "cartesian", "--duration", "1.5", "--no-progress"],
    "hil": ["hil", "--duration", "0.5"],
}
#: Their exit statuses: 0.5 s of HIL is all transient, and the run says so.
EXPECTED = {"simulate": exit_codes.OK, "hil": exit_codes.NOT_CONVERGED}


def make_run(tmp_path_factory, kind: str):
    """Run ``smc-hil`` in this process (hil still starts its plant and controller processes)."""
    out = tmp_path_factory.mktemp(kind)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(REPO_ROOT)
        assert main([*RUNS[kind], "--out", str(out)]) == EXPECTED[kind]
    return out


@pytest.fixture(scope="session")
def sim_run(tmp_path_factory):
    """A simulate run folder: cartesian, 1.5 s at 10 kHz (converges: goals met)."""
    return make_run(tmp_path_factory, "simulate")


@pytest.fixture(scope="session")
def hil_run(tmp_path_factory):
    """A HIL run folder: default config (embedded bus, lockstep), 0.5 s at 1 kHz, trace.blf."""
    return make_run(tmp_path_factory, "hil")


@pytest.fixture(params=sorted(RUNS))
def any_run(request):
    """Each kind of run folder in turn."""
    return request.getfixturevalue({"simulate": "sim_run", "hil": "hil_run"}[request.param])
