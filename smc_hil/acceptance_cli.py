"""``smc-hil test``: the shipped acceptance suite (``hil_configs/acceptance/``) under pytest.

pytest runs in a subprocess (``python -m pytest``) with the smc-hil plugin (``--hil-config``,
``--hil-bus``, ``--hil-out`` pass through); the exit status is pytest's. ``--junit FILE`` writes
JUnit XML that validates against the JUnit schema of Jenkins' xUnit plugin (junit-10.xsd):
that schema has no ``<properties>`` inside ``<testcase>``, so each test's properties are moved
to its suite, named ``<classname>::<test>::<property>`` (``--junit-native`` keeps pytest's
per-testcase properties, which Jenkins' JUnit plugin, GitLab and junitparser also read).
``--html FILE`` is pytest-html's self-contained report.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
from pathlib import Path

from smc_hil.errors import UserError
from smc_hil.paths import config_dir

#: The shipped suite, a folder of the configs (package data).
SUITE = "acceptance"

EPILOG = """\
examples:
  smc-hil test                                        # the suite on the embedded bus
  smc-hil test --junit runs/acceptance.xml -m "not realtime"
  smc-hil test --hil-bus socketcan:vcan0              # the same suite on vcan0
  smc-hil test --hil-config rig.toml --hil-bus socketcan:can0 --hil-out runs/rig
  smc-hil test -n 2 --html runs/acceptance.html       # two workers (pytest-xdist)
  smc-hil test -- --lf -vv                            # any other pytest arguments after --
Exit status: pytest's (0 all passed, 1 some failed, 2 interrupted, 4 usage error, 5 no tests
collected).
"""

#: Options passed to pytest as they are: (flags, argparse keywords).
PASSED = ((("-k",), {"metavar": "EXPR", "help": "only tests matching EXPR (pytest -k)"}),
          (("-m",), {"metavar": "MARKEXPR", "help": "only tests with these marks, e.g. "
                                                    "'not realtime' (pytest -m)"}),
          (("-n",), {"metavar": "N", "help": "N workers (pytest-xdist)"}),
          (("--hil-config",), {"metavar": "FILE", "help": "HIL config of the suite's runs"}),
          (("--hil-bus",), {"metavar": "KIND[:CHANNEL]",
                            "help": "aim every HIL run at this bus, e.g. socketcan:vcan0"}),
          (("--hil-out",), {"metavar": "DIR", "help": "keep the run folders in DIR"}),
          (("--hil-report",), {"choices": ("failed", "all", "none"),
                               "help": "which runs get report.html (default failed)"}))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("--junit", metavar="FILE", help="JUnit XML for a CI server")
    parser.add_argument("--junit-native", action="store_true",
                        help="keep pytest's <properties> inside each <testcase> (not valid "
                             "against Jenkins' xUnit schema)")
    parser.add_argument("--html", metavar="FILE", help="HTML report (pytest-html)")
    parser.add_argument("--suite", metavar="DIR", default=None,
                        help=f"test folder (default: the shipped hil_configs/{SUITE}/)")
    for flags, kwargs in PASSED:
        parser.add_argument(*flags, **kwargs)
    parser.add_argument("-x", "--exitfirst", action="store_true", help="stop at the first failure")
    parser.add_argument("pytest_args", nargs="*", metavar="-- PYTEST_ARGS",
                        help="further pytest arguments, after --")


def run(args: argparse.Namespace) -> int:
    suite = Path(args.suite) if args.suite else config_dir() / SUITE
    if not suite.exists():
        raise UserError(f"--suite: {suite}: no such folder")
    argv = [sys.executable, "-m", "pytest", str(suite), "-p", "no:cacheprovider",
            "-o", "junit_family=xunit2", *_passed(args), *args.pytest_args]
    if args.junit:
        argv.append(f"--junitxml={args.junit}")
    if args.html:
        if importlib.util.find_spec("pytest_html") is None:
            raise UserError("--html: needs pytest-html (pip install 'smc-hil[acceptance]')")
        argv += [f"--html={args.html}", "--self-contained-html"]
    status = subprocess.run(argv, check=False).returncode
    if args.junit and not args.junit_native and Path(args.junit).is_file():
        to_suite_properties(Path(args.junit))
    return status


def _passed(args: argparse.Namespace) -> list[str]:
    argv = ["-x"] if args.exitfirst else []
    for flags, _ in PASSED:
        value = getattr(args, flags[0].lstrip("-").replace("-", "_"))
        if value is not None:
            argv += [flags[0], value]
    if args.n is not None:  # a scenario's tests (xdist_group) on one worker: its run made once
        argv += ["--dist", "loadgroup"]
    return argv


def to_suite_properties(path: Path) -> None:
    """Move every ``<testcase>``'s ``<properties>`` to its ``<testsuite>`` (one block after the
    suite's own), each named ``classname::name::property``: the form junit-10.xsd accepts."""
    from lxml import etree
    tree = etree.parse(str(path))
    for suite in tree.iter("testsuite"):
        moved = etree.Element("properties")
        for case in suite.findall("testcase"):
            for block in case.findall("properties"):
                for prop in block.findall("property"):
                    name = f"{case.get('classname', '')}::{case.get('name')}::{prop.get('name')}"
                    etree.SubElement(moved, "property", name=name, value=prop.get("value", ""))
                case.remove(block)
        if len(moved):
            own = suite.find("properties")
            suite.insert(suite.index(own) + 1 if own is not None else 0, moved)
    tree.write(str(path), xml_declaration=True, encoding="utf-8")
