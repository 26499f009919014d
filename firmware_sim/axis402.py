"""One axis's CiA 402 power state machine (CiA 402 figure 4), pure: controlwords in, a state and a
statusword out. The device (``firmware_sim.cia402_node``) runs one per axis."""

from __future__ import annotations

from hilservo.shared.cia402.objects import (
    FAULT,
    FAULT_REACTION_ACTIVE,
    OPERATION_ENABLED,
    QUICK_STOP_ACTIVE,
    READY_TO_SWITCH_ON,
    SWITCH_ON_DISABLED,
    SWITCHED_ON,
    statusword,
)

SHUTDOWN, SWITCH_ON, ENABLE_OPERATION, DISABLE_VOLTAGE, QUICK_STOP, FAULT_RESET = (
    "shutdown", "switch_on", "enable_operation", "disable_voltage", "quick_stop", "fault_reset")

# (state, command) -> next state; a command with no entry leaves the state as it is
TRANSITIONS = {
    (SWITCH_ON_DISABLED, SHUTDOWN): READY_TO_SWITCH_ON,  # 2
    (READY_TO_SWITCH_ON, SWITCH_ON): SWITCHED_ON,  # 3
    (READY_TO_SWITCH_ON, ENABLE_OPERATION): OPERATION_ENABLED,  # 3 + 4
    (SWITCHED_ON, ENABLE_OPERATION): OPERATION_ENABLED,  # 4
    (OPERATION_ENABLED, SWITCH_ON): SWITCHED_ON,  # 5: disable operation
    (SWITCHED_ON, SHUTDOWN): READY_TO_SWITCH_ON,  # 6
    (READY_TO_SWITCH_ON, DISABLE_VOLTAGE): SWITCH_ON_DISABLED,  # 7
    (READY_TO_SWITCH_ON, QUICK_STOP): SWITCH_ON_DISABLED,  # 7
    (OPERATION_ENABLED, SHUTDOWN): READY_TO_SWITCH_ON,  # 8
    (OPERATION_ENABLED, DISABLE_VOLTAGE): SWITCH_ON_DISABLED,  # 9
    (SWITCHED_ON, DISABLE_VOLTAGE): SWITCH_ON_DISABLED,  # 10
    (SWITCHED_ON, QUICK_STOP): SWITCH_ON_DISABLED,  # 10
    (OPERATION_ENABLED, QUICK_STOP): QUICK_STOP_ACTIVE,  # 11
    (QUICK_STOP_ACTIVE, DISABLE_VOLTAGE): SWITCH_ON_DISABLED,  # 12
    (QUICK_STOP_ACTIVE, ENABLE_OPERATION): OPERATION_ENABLED,  # 16
}


def command(controlword: int) -> str:
    """The device-control command a controlword gives (bits 7, 3, 2, 1, 0; CiA 402 table 5)."""
    if controlword & 0x80:
        return FAULT_RESET
    if not controlword & 0x02:
        return DISABLE_VOLTAGE
    if not controlword & 0x04:
        return QUICK_STOP
    if not controlword & 0x01:
        return SHUTDOWN
    if not controlword & 0x08:
        return SWITCH_ON
    return ENABLE_OPERATION


class Axis402:
    def __init__(self):
        self.state = SWITCH_ON_DISABLED
        self.controlword = 0

    @property
    def statusword(self) -> int:
        return statusword(self.state)

    def on_controlword(self, word: int) -> str:
        """Apply a controlword; fault reset acts on the rising edge of bit 7 (transition 15)."""
        rising_reset = word & 0x80 and not self.controlword & 0x80
        self.controlword = word
        cmd = command(word)
        if cmd == FAULT_RESET:
            if rising_reset and self.state == FAULT:
                self.state = SWITCH_ON_DISABLED
        else:
            self.state = TRANSITIONS.get((self.state, cmd), self.state)
        return self.state

    def fault(self) -> None:
        """Fault reaction (13) then Fault (14): the outputs are zeroed at once, so the reaction is over."""
        if self.state != FAULT:
            self.state = FAULT_REACTION_ACTIVE
            self.state = FAULT

    def quick_stop_done(self) -> None:
        """Quick stop option 2: after the stop, Switch on disabled (transition 12)."""
        if self.state == QUICK_STOP_ACTIVE:
            self.state = SWITCH_ON_DISABLED
