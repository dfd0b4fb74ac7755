"""A Ctrl-C that Python swallows (raised inside a gc callback, "Exception ignored") still stops
the sweep: bridge/sweep/engine.py's _CtrlC remembers it and the sweep checks after each batch."""

from __future__ import annotations

import os
import signal
import time

import pytest

from bridge.sweep.engine import _CtrlC


def test_a_swallowed_ctrl_c_is_raised_again_at_the_next_check():
    with _CtrlC() as ctrl_c:
        ctrl_c.check()  # nothing pressed: nothing raised
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)  # the handler runs here and raises
        except KeyboardInterrupt:
            pass  # lost, as in a gc callback
        with pytest.raises(KeyboardInterrupt):
            ctrl_c.check()


def test_the_previous_handler_is_back_after_the_sweep():
    before = signal.getsignal(signal.SIGINT)
    with _CtrlC():
        assert signal.getsignal(signal.SIGINT) is not before
    assert signal.getsignal(signal.SIGINT) is before
