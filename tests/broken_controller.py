"""A deliberately broken smc-dbc controller for the conformance test: it announces READY, then
answers every measurement head it sees (until ``seconds`` pass or
the measurements stop for QUIET_S) -- without checking its CRC or range -- with a command
whose counter is one too high. Built on tests/independent_node.py's packing and CRC."""

from __future__ import annotations

import sys
import time

import can
from independent_node import CTRL_STATE, HIL_CMD, HIL_CTRL_STATUS, HIL_MEAS, msg, pack, protect

#: It leaves after this long without a measurement to answer, once it has answered one [s].
QUIET_S = 3.0


def main(channel: str, seconds: float) -> int:
    with can.Bus(interface="unix_dgram", channel=channel, send_timeout=1.0) as bus:
        end, status, answered = time.monotonic() + seconds, 0, 0.0
        ready = pack(HIL_CTRL_STATUS, {"state": CTRL_STATE["READY"], "cycle_index": 0})
        bus.send(msg(HIL_CTRL_STATUS, protect(HIL_CTRL_STATUS, ready, status)))
        while time.monotonic() < end:
            if answered and time.monotonic() - answered > QUIET_S:
                break  # the session is over: nothing to answer any more
            m = bus.recv(0.1)
            if m is None or m.arbitration_id != HIL_MEAS or len(m.data) < 3:
                if m is None and status < 50:  # READY until something comes
                    status += 1
                    bus.send(msg(HIL_CTRL_STATUS, protect(HIL_CTRL_STATUS, ready, status)))
                continue
            cmd = pack(HIL_CMD, {"u1": 0.0, "u2": 0.0})
            bus.send(msg(HIL_CMD, protect(HIL_CMD, cmd, m.data[2] + 1)))  # wrong counter
            answered = time.monotonic()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], float(sys.argv[2])))
