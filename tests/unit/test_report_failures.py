"""``hil``'s failure lines name the causes only: a child ``hil`` stopped itself (SIGTERM, then
SIGKILL when its shutdown outlasted the stop timeout) is not reported as a process that died."""

import json

from bridge.hil.run import STOPPED_FILE, report_failures


def _write(out, codes, stopped):
    (out / "exit_codes.json").write_text(json.dumps(codes))
    if stopped is not None:
        (out / STOPPED_FILE).write_text(json.dumps(stopped))


def test_a_child_hil_stopped_is_not_named_as_a_cause(tmp_path, capsys):
    _write(tmp_path, {"controller": -9, "plant": -9}, ["controller"])
    (tmp_path / "plant.log").write_text("stepping\n")
    report_failures(tmp_path)
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"smc-hil: plant exited with status -9: killed by SIGKILL "
                     f"(see {tmp_path / 'plant.log'})"]


def test_without_the_stopped_file_every_failed_child_is_named(tmp_path, capsys):
    _write(tmp_path, {"controller": -15, "plant": 1}, None)  # 1: failed
    (tmp_path / "plant.log").write_text("first\nthe last line says why\n")
    report_failures(tmp_path)
    err = capsys.readouterr().err
    assert "controller exited with status -15: killed by SIGTERM" in err
    assert "plant exited with status 1: the last line says why" in err


def test_outcome_statuses_get_no_process_line(tmp_path, capsys):
    _write(tmp_path, {"controller": 0, "plant": 4}, [])  # 4: went safe, an outcome of its own
    report_failures(tmp_path)
    assert capsys.readouterr().err == ""
