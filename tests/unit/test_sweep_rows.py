"""A task's rows travel to the client as one packed blob and come back equal, value for value."""

import math

from bridge.sweep.runner import pack_rows, unpack_rows


def test_rows_come_back_equal_with_none_nan_lists_and_nested_names():
    rows = [{"run_id": 3, "error": None, "final_q1": 0.1 + 0.2, "u1_range": [-1.5, 2.0],
             "channel.frames_lost": 7, "converged": True, "reaching_time_s": float("nan")},
            {"run_id": 4, "error": "PlantError: mu > mu_s", "converged": False}]
    blob = pack_rows(rows)
    assert isinstance(blob, bytes)
    back = unpack_rows(blob)
    assert back[1] == rows[1] and back[0]["final_q1"] == 0.1 + 0.2
    assert math.isnan(back[0]["reaching_time_s"])
    assert {k: v for k, v in back[0].items() if k != "reaching_time_s"} == \
        {k: v for k, v in rows[0].items() if k != "reaching_time_s"}
    assert list(back[0]) == list(rows[0])          # column order kept
