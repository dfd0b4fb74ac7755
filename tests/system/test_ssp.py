"""``smc-hil export-ssp``: the SSP archive, its checker, and the closed loop in libcosim and in
FMPy's SSP simulation against ``simulate --coupling parallel`` (bridge/sim/ssp.py).

Tolerance: TOL = 1e-9 (the issue's bound) on q1 [m], lambda [N], u1, u2 [N] (drive: x1 [m],
x2 [m/s], u [N]). The masters form the communication points differently (libcosim from integer
nanoseconds, FMPy by t += h), so the FMUs see times that differ in the last bits; measured
differences are 1e-16 .. 7e-11 over the full scenarios (README "The closed loop in other tools"),
but one: libcosim on friction-1dof at 10 kHz (LIBCOSIM_DRIFT).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.ssp.ssd import read_ssd, read_ssv

from bridge.config.scenario import load_scenario
from bridge.sim import ssp
from bridge.sim.simulate import ClosedLoop
from fmu_src import controller_params
from smc_hil.cli import main
from smc_hil.errors import ConfigError
from smc_hil.paths import config_dir

TOL = 1e-9
COMPARED = {"robot": ("q1", "lambda", "u1", "u2"), "drive": ("x1", "x2", "u")}


def export(tmp: Path, name: str, rate: float, duration: float, kind: str | None = None,
           fmi: str = "2.0") -> tuple[Path, object]:
    sc = load_scenario(name, [f"scenario.rate_hz={rate}", f"scenario.duration_s={duration}"])
    path = tmp / f"{name}_{int(rate)}.ssp"
    ssp.write_ssp(ssp.system_of(sc, kind, fmi), path)
    return path, sc


@pytest.fixture(scope="module")
def cartesian_ssp(tmp_path_factory) -> Path:
    return export(tmp_path_factory.mktemp("ssp"), "cartesian", 1000.0, 0.3)[0]


def max_diff(rows: dict, series: dict, family: str) -> dict[str, float]:
    """max |master - simulate| per compared column over the master's rows k = 1..n."""
    n = len(rows["time"])
    return {c: float(np.max(np.abs(rows[c] - series[c][1:n + 1]))) for c in COMPARED[family]}


# ---------------------------------------------------------------------------------------------
# The archive


def test_every_xml_validates_with_fmpys_own_reader(cartesian_ssp) -> None:
    ssd = read_ssd(str(cartesian_ssp), validate=True)          # raises on a schema problem
    assert [c.name for c in ssd.system.elements] == ["plant", "controller"]
    with zipfile.ZipFile(cartesian_ssp) as zf:
        ssvs = [n for n in zf.namelist() if n.endswith(".ssv")]
        assert sorted(ssvs) == ["resources/cartesian.ConstrainedRobot.ssv",
                                "resources/cartesian.SmcController.ssv"]
        for name in ssvs:
            read_ssv(str(cartesian_ssp), resource=name, validate=True)
        raw = zf.read("SystemStructure.ssd")
    # libcosim looks elements up by their prefixed names: a default namespace would fail there
    assert b"<ssd:SystemStructureDescription" in raw and b"<ssd:Connection " in raw
    assert b"xmlns=" not in raw


def test_wiring_and_parameters_are_the_scenarios(cartesian_ssp) -> None:
    c = ssp.check_ssp(cartesian_ssp)
    assert set(c.wires) == {("plant", "q1", "controller", "q1"),
                            ("plant", "q1_dot", "controller", "q1_dot"),
                            ("plant", "lambda", "controller", "lambda"),
                            ("controller", "u1", "plant", "u1"), ("controller", "u2", "plant", "u2"),
                            ("controller", "u2", "controller", "u2_applied")}
    sc = load_scenario("cartesian")
    assert c.components["plant"][2] == sc.fmu_params()
    assert c.components["controller"][2] == controller_params(sc, "suboptimal")
    assert (c.start_s, c.stop_s, c.step_s) == (0.0, 0.3, 0.001)


def test_fmi3_archive_is_written_and_checks(tmp_path) -> None:
    path, _ = export(tmp_path, "friction-1dof", 1000.0, 0.1, fmi="3.0")
    c = ssp.check_ssp(path)
    assert {src for src, _, _ in c.components.values()} == {
        "resources/FrictionDrive1D_fmi3.fmu", "resources/SmcController_fmi3.fmu"}


# ---------------------------------------------------------------------------------------------
# The closed loop in the two masters


@pytest.mark.parametrize("name", ["cartesian", "cartesian-adaptive", "mass", "friction-1dof"])
def test_libcosim_equals_simulate_parallel(tmp_path, name: str) -> None:
    pytest.importorskip("libcosimpy")
    path, sc = export(tmp_path, name, 1000.0, 0.5)
    rows = ssp.aligned(ssp.run_libcosim(path), sc.family)
    series = ClosedLoop(sc, coupling="parallel").run()
    assert max(max_diff(rows, series, sc.family).values()) <= TOL


@pytest.mark.parametrize("name", ["cartesian", "cartesian-adaptive", "mass", "friction-1dof"])
def test_fmpy_equals_simulate_parallel_from_a_zero_exchange(tmp_path, name: str) -> None:
    path, sc = export(tmp_path, name, 1000.0, 0.5)
    rows = ssp.aligned(ssp.run_fmpy(path), sc.family)
    series = ClosedLoop(sc, coupling="parallel", first_exchange="zero").run()
    assert max(max_diff(rows, series, sc.family).values()) <= TOL


def test_fmpys_start_differs_from_libcosims(cartesian_ssp) -> None:
    """Why FMPy is compared from the zero exchange: against the default start it is off by
    far more than TOL (u(0) and y(t_0) never reach the FMUs there)."""
    sc = load_scenario("cartesian", ["scenario.rate_hz=1000", "scenario.duration_s=0.3"])
    rows = ssp.aligned(ssp.run_fmpy(cartesian_ssp), sc.family)
    series = ClosedLoop(sc, coupling="parallel").run()
    assert max(max_diff(rows, series, sc.family).values()) > 1e-3


@pytest.mark.parametrize("master", ["libcosim", "fmpy"])
def test_10khz_equals_simulate_parallel(tmp_path, master: str) -> None:
    pytest.importorskip("libcosimpy")
    path, sc = export(tmp_path, "cartesian-adaptive", 10000.0, 0.2)
    run, first = (ssp.run_libcosim, "outputs") if master == "libcosim" else (ssp.run_fmpy, "zero")
    rows = ssp.aligned(run(path), sc.family)
    series = ClosedLoop(sc, coupling="parallel", first_exchange=first).run()
    assert max(max_diff(rows, series, sc.family).values()) <= TOL


#: libcosim forms t_k from integer nanoseconds, simulate as k dt: the plant's last internal
#: sub-step (up to t_k + h) differs in its last bits. In friction-1dof at 10 kHz the drive
#: hunts in stiction near its set point for seconds, where such bits grow: measured, within
#: 1e-9 up to t = 1.19 s, then one switching decision of the law flips (0.036 N in u, 7e-6 m/s
#: in x2 by 8 s). FMPy (t += h) and the container stay within 3e-12 there.
LIBCOSIM_DRIFT = pytest.mark.xfail(strict=True, reason="libcosim's nanosecond clock: last-bit "
                                   "differences of t_k grow in the 8 s stiction hunt (module text)")


@pytest.mark.slow
@pytest.mark.parametrize("master", ["libcosim", "fmpy"])
@pytest.mark.parametrize("rate", [1000.0, 10000.0])
@pytest.mark.parametrize("name", ["cartesian", "cartesian-adaptive", "mass", "friction-1dof"])
def test_full_scenario_equals_simulate_parallel(tmp_path, name: str, rate: float, master: str,
                                                request) -> None:
    """The issue's claim over each scenario's own duration (5 s; friction-1dof 8 s)."""
    pytest.importorskip("libcosimpy")
    if (master, name, rate) == ("libcosim", "friction-1dof", 10000.0):
        request.applymarker(LIBCOSIM_DRIFT)
    sc0 = load_scenario(name)
    path, sc = export(tmp_path, name, rate, sc0.run["duration_s"])
    run, first = (ssp.run_libcosim, "outputs") if master == "libcosim" else (ssp.run_fmpy, "zero")
    rows = ssp.aligned(run(path), sc.family)
    series = ClosedLoop(sc, coupling="parallel", first_exchange=first).run()
    diffs = max_diff(rows, series, sc.family)
    assert max(diffs.values()) <= TOL, diffs


# ---------------------------------------------------------------------------------------------
# The checker: one line naming file, element and what is allowed


def mutate(src: Path, dst: Path, entry: str, edit) -> Path:
    """A copy of the archive ``src`` with ``entry``'s text replaced by ``edit(text)``."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == entry:
                data = edit(data.decode()).encode()
            zout.writestr(item, data)
    return dst


SSD = "SystemStructure.ssd"
CTL_SSV = "resources/cartesian.SmcController.ssv"
PLANT_SSV = "resources/cartesian.ConstrainedRobot.ssv"
BAD = {
    "input as start": (SSD, lambda t: t.replace('startElement="plant" startConnector="q1"',
                                                'startElement="controller" startConnector="q1"'),
                       r"SystemStructure.ssd: ssd:Connection 1 \(controller.q1 -> controller.q1\): "
                       r"startConnector 'q1' of 'controller' is an input \(allowed: an output of "
                       r"controller: u1, u2, s1, s2, q1_ref, lambda_ref\)"),
    "unknown element": (SSD, lambda t: t.replace('endElement="plant" endConnector="u1"',
                                                 'endElement="robot" endConnector="u1"'),
                        r"endElement 'robot' is not a component \(allowed: plant, controller\)"),
    "driven twice": (SSD, lambda t: t.replace('startConnector="u2" endElement="plant"',
                                              'startConnector="u1" endElement="plant"')
                     .replace('endConnector="u2"/>', 'endConnector="u1"/>', 1),
                     r"plant.u1 is already driven by connection \d \(allowed: one connection per input\)"),
    "not connected": (SSD, lambda t: t.replace(
        '<ssd:Connection startElement="plant" startConnector="lambda" endElement="controller" '
        'endConnector="lambda"/>', ''),
        r"ssd:Component 'controller' input 'lambda': not connected"),
    "unit mismatch": (SSD, lambda t: t.replace('startElement="plant" startConnector="q1_dot"',
                                               'startElement="plant" startConnector="lambda"'),
                      r"unit 'N' drives unit 'm/s' \(allowed: equal units\)"),
    "schema": (SSD, lambda t: t.replace("<ssd:Connections>", "<ssd:Wires><ssd:Connections>")
               .replace("</ssd:Connections>", "</ssd:Connections></ssd:Wires>"),
               r"SystemStructure.ssd: line \d+: Element 'ssd:Wires': This element is not expected"),
    "missing parameter": (CTL_SSV, lambda t: _drop_parameter(t, "V_M1"),
                          r"ssd:Component 'controller': ssv:Parameter 'V_M1': missing from the "
                          r"component's parameter sets"),
    "out of range": (PLANT_SSV, lambda t: t.replace('name="m1">\n      <ssv:Real value="1.5"',
                                                    'name="m1">\n      <ssv:Real value="-1.5"'),
                     r"cartesian.ConstrainedRobot.ssv: ssv:Parameter 'm1': value -1.5 is out of "
                     r"range \(allowed: 1e-06 <= m1 <= 1e\+06 kg\)"),
    "not finite": (CTL_SSV, lambda t: t.replace('name="V_M2">\n      <ssv:Real value="15.0"',
                                                'name="V_M2">\n      <ssv:Real value="INF"'),
                   r"ssv:Parameter 'V_M2': value INF is not finite"),
    "unknown parameter": (PLANT_SSV, lambda t: t.replace('name="mu_s"', 'name="mu_static"'),
                          r"ssv:Parameter 'mu_static': not a parameter of ConstrainedRobot"),
    "missing set": (SSD, lambda t: t.replace("cartesian.SmcController.ssv", "other.ssv"),
                    r"ssd:ParameterBinding source: 'resources/other.ssv' is not in the archive"),
}


def _drop_parameter(text: str, name: str) -> str:
    start = text.index(f'<ssv:Parameter name="{name}">')
    end = text.index("</ssv:Parameter>", start) + len("</ssv:Parameter>")
    return text[:start] + text[end:]


@pytest.mark.parametrize("case", sorted(BAD))
def test_checker_names_file_element_and_allowed(cartesian_ssp, tmp_path, case: str) -> None:
    entry, edit, message = BAD[case]
    bad = mutate(cartesian_ssp, tmp_path / "bad.ssp", entry, edit)
    with pytest.raises(ConfigError, match=message) as err:
        ssp.check_ssp(bad)
    assert "\n" not in str(err.value) and str(bad) in str(err.value)


def test_range_bound_in_the_message_is_the_fmus() -> None:
    """The out-of-range case above quotes the plant FMU's declared min/max for m1."""
    md = read_model_description(str(ssp.system_of(load_scenario("cartesian")).components[0].fmu))
    m1 = next(v for v in md.modelVariables if v.name == "m1")
    assert (float(m1.min), float(m1.max)) == (1e-6, 1e6)


def test_check_config_reads_ssp_and_ssv(cartesian_ssp, tmp_path, capsys) -> None:
    assert main(["check-config", str(cartesian_ssp)]) == 0
    out = capsys.readouterr().out
    assert "connection controller.u2 -> controller.u2_applied" in out
    with zipfile.ZipFile(cartesian_ssp) as zf:
        (tmp_path / "cartesian.SmcController.ssv").write_bytes(zf.read(CTL_SSV))
        bad = zf.read(PLANT_SSV).decode().replace('<ssv:Real value="0.2"', '<ssv:Real value="2000.0"', 1)
    (tmp_path / "cartesian.ConstrainedRobot.ssv").write_text(bad)
    assert main(["check-config", str(tmp_path / "cartesian.SmcController.ssv")]) == 0
    capsys.readouterr()
    assert main(["check-config", str(tmp_path / "cartesian.ConstrainedRobot.ssv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ssv:Parameter 'gamma': value 2000.0 is out of range" in err[0]


def test_cli_export_ssp(tmp_path, capsys) -> None:
    out = tmp_path / "sub" / "c.ssp"
    assert main(["export-ssp", "--scenario", "friction-1dof", "--rate", "500", "--duration", "0.2",
                 "--out", str(out)]) == 0
    assert ssp.check_ssp(out).step_s == pytest.approx(0.002, abs=0.0)
    capsys.readouterr()
    assert main(["export-ssp", "--scenario", "cartesian", "--out", str(tmp_path / "c.zip")]) == 2
    assert main(["export-ssp", "--scenario", "cartesian", "--controller", "lqr",
                 "--out", str(tmp_path / "d.ssp")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "allowed: FILE.ssp" in err[0] and "lqr" in err[1]
    assert not (tmp_path / "d.ssp").exists()


def test_not_a_zip_is_one_line(tmp_path) -> None:
    bad = tmp_path / "x.ssp"
    bad.write_text("hello")
    with pytest.raises(ConfigError, match=r"x.ssp: archive: not a zip archive"):
        ssp.check_ssp(bad)


def test_a_plant_fmu_scenario_is_refused_in_one_line(tmp_path, capsys) -> None:
    lag = config_dir() / "examples" / "plants" / "cartesian-lag.toml"
    assert main(["export-ssp", "--scenario", str(lag), "--out", str(tmp_path / "l.ssp")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "[plant_fmu]: export-ssp packs the built-in plant FMUs only" in err[0]
    assert not (tmp_path / "l.ssp").exists()
