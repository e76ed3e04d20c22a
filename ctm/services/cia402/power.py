"""The CiA 402 power state machine, as a servo runs it: its controlword in, its state out.

The drive steps it through canopen's BaseNode402 (the master side); the emulated servos step it
here. State names and statusword bits are canopen's (`State402`), so both ends read the same.
"""

from __future__ import annotations

from canopen.profiles.p402 import State402

FAULT = "FAULT"
FAULT_REACTION = "FAULT REACTION ACTIVE"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
ENABLED = "OPERATION ENABLED"
QUICK_STOP = "QUICK STOP ACTIVE"

FAULT_RESET_BIT = 0x80

# (state, command) → the next state, numbered as in CiA 402; a command absent here leaves the
# state as it is. Quick stop holds in QUICK STOP ACTIVE (quick stop option codes 5–8), from where
# enable operation resumes (16).
TRANSITIONS = {
    (SWITCH_ON_DISABLED, "shutdown"): READY,  # 2
    (READY, "switch on"): SWITCHED_ON,  # 3
    (READY, "enable operation"): ENABLED,  # 3 + 4
    (SWITCHED_ON, "enable operation"): ENABLED,  # 4
    (ENABLED, "switch on"): SWITCHED_ON,  # 5: disable operation
    (SWITCHED_ON, "shutdown"): READY,  # 6
    (READY, "disable voltage"): SWITCH_ON_DISABLED,  # 7
    (READY, "quick stop"): SWITCH_ON_DISABLED,  # 7
    (ENABLED, "shutdown"): READY,  # 8
    (ENABLED, "disable voltage"): SWITCH_ON_DISABLED,  # 9
    (SWITCHED_ON, "disable voltage"): SWITCH_ON_DISABLED,  # 10
    (SWITCHED_ON, "quick stop"): SWITCH_ON_DISABLED,  # 10
    (ENABLED, "quick stop"): QUICK_STOP,  # 11
    (QUICK_STOP, "disable voltage"): SWITCH_ON_DISABLED,  # 12
    (FAULT, "fault reset"): SWITCH_ON_DISABLED,  # 15
    (QUICK_STOP, "enable operation"): ENABLED,  # 16
}


def command_of(controlword: int, previous: int) -> str:
    """The device control command a controlword gives (bits 0–3 and 7), `previous` being the one
    before it: a fault reset is bit 7's rising edge, and while bit 7 stays set nothing else counts."""
    if controlword & FAULT_RESET_BIT:
        return "none" if previous & FAULT_RESET_BIT else "fault reset"
    if not controlword & 0x2:
        return "disable voltage"
    if not controlword & 0x4:
        return "quick stop"
    if not controlword & 0x1:
        return "shutdown"
    return "enable operation" if controlword & 0x8 else "switch on"


def next_state(state: str, controlword: int, previous: int) -> str:
    return TRANSITIONS.get((state, command_of(controlword, previous)), state)


def statusword(state: str) -> int:
    """The statusword of `state`: the bits State402 reads it by."""
    return State402.SW_MASK[state][1]
