"""Property: every command that reads a config answers a broken one with exit 2 and one line
naming it -- never a traceback -- and writes nothing (issue 13, "Configs").

The documents are shipped configs and scenarios with one random mutation (a key dropped, a value
replaced by one of another type or out of range, an unknown key or table added), plus arbitrary
TOML-like text; the ``--set`` items are random keys and values on a shipped config. Commands run
in this process through ``smc_hil.cli.main`` (as the console script does), so an unexpected
exception fails the test with its traceback.
"""

from __future__ import annotations

import math
import tempfile
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.config.hil_config import SCHEMA
from smc_hil import CONFIG_DIR
from smc_hil.cli import main

SHIPPED = {"hil": CONFIG_DIR / "default.toml", "cia402": CONFIG_DIR / "cia402-sim.toml",
           "scenario": CONFIG_DIR / "scenarios" / "cartesian.toml",
           "drive": CONFIG_DIR / "scenarios" / "friction-1dof.toml"}
#: (command line with {file} and {out}) per kind of document.
COMMANDS = {
    "hil": [["check-config", "{file}"], ["hil", "--config", "{file}", "--out", "{out}"],
            ["plant", "--config", "{file}", "--out", "{out}"],
            ["controller", "--config", "{file}", "--out", "{out}"]],
    "cia402": [["check-config", "{file}"], ["cia402-sim", "--config", "{file}", "--out", "{out}"]],
    "scenario": [["check-config", "{file}"],
                 ["simulate", "--scenario", "{file}", "--out", "{out}", "--no-progress"]],
    "drive": [["check-config", "{file}"],
              ["simulate", "--scenario", "{file}", "--out", "{out}", "--no-progress"]],
}
FUZZ = settings(max_examples=25, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture])

scalars = st.one_of(st.booleans(), st.integers(-10**12, 10**12), st.text(max_size=12),
                    st.floats(allow_nan=False, allow_infinity=False, width=64),
                    st.lists(st.floats(-1e3, 1e3), max_size=3))


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if not isinstance(v, float) or math.isfinite(v) else "nan"
    if isinstance(v, str):
        return '"' + v.encode("unicode_escape").decode("ascii").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(type(v))


def dump(data: dict, prefix: str = "") -> str:
    """A small TOML writer for nested tables of scalars and lists."""
    lines = [f'"{k}" = {toml_value(v)}' for k, v in data.items() if not isinstance(v, dict)]
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{prefix}.{k}" if prefix else k
            lines.append(f'\n["{name}"]' if "." not in k else f'\n[{name!r}]')
            lines.append(dump(v, name))
    return "\n".join(lines)


def leaves(data: dict, path: tuple = ()) -> list[tuple]:
    out = []
    for k, v in data.items():
        out += leaves(v, path + (k,)) if isinstance(v, dict) else [path + (k,)]
    return out


@st.composite
def mutated(draw, kind: str) -> str:
    data = tomllib.loads(SHIPPED[kind].read_text())
    keys = leaves(data)
    path = draw(st.sampled_from(keys))
    node = data
    for p in path[:-1]:
        node = node[p]
    action = draw(st.sampled_from(["drop", "replace", "add_key", "add_table"]))
    if action == "drop":
        del node[path[-1]]
    elif action == "replace":
        old = node[path[-1]]
        new = draw(scalars.filter(lambda v: type(v) is not type(old) or v != old))
        node[path[-1]] = new
    elif action == "add_key":
        node[draw(st.text("abcdefxyz_", min_size=1, max_size=8)) + "_fuzz"] = draw(scalars)
    else:
        data[draw(st.text("abcdefxyz", min_size=1, max_size=8)) + "_fuzz"] = {"k": draw(scalars)}
    return dump(data)


def run_cli(argv_template: list[str], file: Path, out: Path, capsys,
            extra: tuple[str, ...] = ()) -> tuple[int, str]:
    argv = [a.format(file=file, out=out) for a in argv_template] + list(extra)
    capsys.readouterr()
    status = main(argv)
    return status, capsys.readouterr().err


def fresh(tmp_path: Path) -> Path:
    """An output folder no example has used (hypothesis reuses one tmp_path for all)."""
    return Path(tempfile.mkdtemp(dir=tmp_path)) / "out"


def assert_refused_in_one_line(status: int, err: str, out: Path) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert status == 2, err
    assert len(lines) == 1 and lines[0].startswith("smc-hil: "), err
    assert "Traceback" not in err
    assert not out.exists(), "a refused run wrote its output folder"


def _accepted_by_check_config(file: Path, capsys) -> bool:
    status, _err = run_cli(["check-config", "{file}"], file, file.parent / "unused", capsys)
    return status == 0


@pytest.mark.parametrize("kind", sorted(COMMANDS))
@FUZZ
@given(data=st.data())
def test_a_broken_config_is_one_line_and_exit_2_for_every_command(kind, data, tmp_path, capsys):
    text = data.draw(mutated(kind))
    file = tmp_path / f"fuzz-{kind}.toml"
    file.write_text(text)
    if _accepted_by_check_config(file, capsys):
        return  # the mutation kept it valid (e.g. a value replaced by an allowed one)
    for template in COMMANDS[kind]:
        out = fresh(tmp_path)
        status, err = run_cli(template, file, out, capsys)
        assert_refused_in_one_line(status, err, out)


@FUZZ
@given(text=st.text(max_size=200))
def test_arbitrary_text_is_refused_in_one_line(text, tmp_path, capsys):
    file = tmp_path / "junk.toml"
    file.write_text(text)
    for template in (COMMANDS["hil"][0], COMMANDS["hil"][1], COMMANDS["scenario"][1]):
        out = fresh(tmp_path)
        status, err = run_cli(template, file, out, capsys)
        assert_refused_in_one_line(status, err, out)


def _schema_keys() -> list[str]:
    def walk(node, prefix=""):
        for k, v in node.items():
            yield from (walk(v, f"{prefix}{k}.") if isinstance(v, dict) else [f"{prefix}{k}"])
    return sorted(walk(SCHEMA))


@FUZZ
@given(key=st.one_of(st.sampled_from(_schema_keys()), st.text(max_size=20)),
       value=st.one_of(st.text(max_size=20), scalars.map(toml_value)))
def test_random_set_items_are_accepted_or_refused_in_one_line(key, value, tmp_path, capsys):
    status, err = run_cli(["check-config", "{file}"], SHIPPED["hil"], tmp_path / "out", capsys,
                          extra=("--set", f"{key}={value}"))
    assert status in (0, 2), err
    if status == 2:
        assert_refused_in_one_line(status, err, tmp_path / "out")
