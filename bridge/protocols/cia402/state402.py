"""The drive side of the CiA 402 power state machine (what a simulated drive runs).

canopen's ``BaseNode402`` is the master side (it writes the controlword and reads the
statusword); ``LocalNode`` has no state machine, so this module supplies one. Pure: the
controlword goes in, the state and statusword come out.
"""

from __future__ import annotations

import math

NOT_READY = "NOT READY TO SWITCH ON"
DISABLED = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
ENABLED = "OPERATION ENABLED"
QUICK_STOP = "QUICK STOP ACTIVE"
FAULT_REACTION = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

#: Statusword bits 0-6 of each state (CiA 402 table 30); bit 4 "voltage enabled" is set
#: whenever power is on, bit 9 "remote" always (the drive obeys the bus).
_STATUS = {
    NOT_READY: 0x00, DISABLED: 0x40, READY: 0x31, SWITCHED_ON: 0x33, ENABLED: 0x37,
    QUICK_STOP: 0x17, FAULT_REACTION: 0x1F, FAULT: 0x18,
}
REMOTE = 0x0200
FAULT_RESET_BIT = 0x0080

#: Abort connection option codes (0x6007) and the state each one leads to.
ABORT_REACTIONS = {0: None, 1: FAULT, 2: DISABLED, 3: QUICK_STOP}

#: Quick stop option codes (0x605A), simplified for a torque drive: 0 torque off at once, then
#: SWITCH ON DISABLED; 1, 2 ramp the torque to zero (0x6085), then SWITCH ON DISABLED; 5, 6 ramp
#: and stay in QUICK STOP ACTIVE. (CiA 402's slow-down ramp of 1 and 5 is the same ramp here.)
QUICK_STOP_OPTIONS = (0, 1, 2, 5, 6)
QUICK_STOP_STAYS = (5, 6)


def quick_stop_torque(start_permille: int, slope_permille_per_s: float, elapsed_s: float,
                      option_code: int) -> int:
    """Torque [per mille] ``elapsed_s`` [s] into a quick stop that began at ``start_permille``.

    The magnitude falls linearly at ``slope_permille_per_s`` (0x6085 read as a torque slope:
    a torque drive has no deceleration to apply) and stops at zero, never changing sign;
    option code 0 cuts it at once. Whole per mille, rounded toward zero.
    """
    if option_code == 0:
        return 0
    left = max(0.0, abs(start_permille) - slope_permille_per_s * elapsed_s)
    return int(math.copysign(math.floor(left + 1e-9), start_permille))


def command(controlword: int) -> str:
    """Name the device control command of a controlword (bits 0-3 and 7)."""
    cw = controlword & 0x8F
    if cw & 0x02 == 0:
        return "disable voltage"
    if cw & 0x06 == 0x02:
        return "quick stop"
    if cw & 0x07 == 0x06:
        return "shutdown"
    if cw & 0x0F == 0x07:
        return "switch on"
    if cw & 0x0F == 0x0F:
        return "enable operation"
    return "none"


#: (state, command) -> next state; transitions numbered as in CiA 402 figure 4.
_TRANSITIONS = {
    (DISABLED, "shutdown"): READY,                 # 2
    (READY, "switch on"): SWITCHED_ON,             # 3
    (READY, "enable operation"): SWITCHED_ON,      # 3 (then 4 on the next command)
    (SWITCHED_ON, "enable operation"): ENABLED,    # 4
    (ENABLED, "switch on"): SWITCHED_ON,           # 5
    (SWITCHED_ON, "shutdown"): READY,              # 6
    (READY, "disable voltage"): DISABLED,          # 7
    (READY, "quick stop"): DISABLED,               # 7
    (ENABLED, "shutdown"): READY,                  # 8
    (ENABLED, "disable voltage"): DISABLED,        # 9
    (SWITCHED_ON, "disable voltage"): DISABLED,    # 10
    (SWITCHED_ON, "quick stop"): DISABLED,         # 10
    (ENABLED, "quick stop"): QUICK_STOP,           # 11
    (QUICK_STOP, "disable voltage"): DISABLED,     # 12
    (QUICK_STOP, "enable operation"): ENABLED,     # 16
}


class DriveStateMachine:
    """CiA 402 state machine of one drive; ``apply`` once per received controlword."""

    def __init__(self) -> None:
        self.state = NOT_READY
        self._last_cw = 0

    def power_on(self) -> None:
        """Transition 1: self-test passed, the drive waits in SWITCH ON DISABLED."""
        if self.state == NOT_READY:
            self.state = DISABLED

    def apply(self, controlword: int) -> str:
        """Apply one controlword; return the new state."""
        rising_reset = controlword & FAULT_RESET_BIT and not self._last_cw & FAULT_RESET_BIT
        self._last_cw = controlword
        if self.state == FAULT_REACTION:
            self.state = FAULT  # 14: the reaction (torque off) is done within one cycle
        if self.state == FAULT:
            if rising_reset:
                self.state = DISABLED  # 15
            return self.state
        self.state = _TRANSITIONS.get((self.state, command(controlword)), self.state)
        return self.state

    def fault(self) -> None:
        """Transition 13: an internal error; torque off, then FAULT."""
        self.state = FAULT_REACTION

    def abort_connection(self, option_code: int) -> None:
        """React to a lost connection as 0x6007 says (0 none, 1 fault, 2 disable, 3 quick stop)."""
        target = ABORT_REACTIONS.get(option_code)
        if target == FAULT:
            self.fault()
        elif target == DISABLED and self.state in (READY, SWITCHED_ON, ENABLED, QUICK_STOP):
            self.state = DISABLED
        elif target == QUICK_STOP and self.state == ENABLED:
            self.state = QUICK_STOP

    def quick_stop_done(self, option_code: int) -> None:
        """The ramp reached zero: transition 12 to SWITCH ON DISABLED unless the option code
        keeps the drive in QUICK STOP ACTIVE (5, 6)."""
        if self.state == QUICK_STOP and option_code not in QUICK_STOP_STAYS:
            self.state = DISABLED

    @property
    def statusword(self) -> int:
        return _STATUS[self.state] | REMOTE

    @property
    def torque_enabled(self) -> bool:
        """Only OPERATION ENABLED applies the target torque; every other state gives zero."""
        return self.state == ENABLED
