"""The DBC's value tables as codes: drive states, fault reasons and CONTROL_COMMAND's commands.

Read from ``dbc/hilservo.dbc`` (the single source of truth) when this module is imported; a name the DBC
lacks fails the import. The controller, the emulated drive and the CiA 402 profile all take them from here.
"""

from __future__ import annotations

from hilservo.shared.protocol import default_protocol

_p = default_protocol()
_state, _reason, _command = _p.states, _p.fault_reasons, _p.commands

# DRIVE_STATE.state
DISABLED: int = _state["DISABLED"]
ENABLED: int = _state["ENABLED"]
FAULT: int = _state["FAULT"]

# DRIVE_STATE.fault_reason, EMERGENCY.fault_reason
NONE: int = _reason["NONE"]
WATCHDOG: int = _reason["WATCHDOG"]
ESTOP: int = _reason["ESTOP"]
FOLLOWING_ERROR: int = _reason["FOLLOWING_ERROR"]
TRAVEL_LIMIT: int = _reason["TRAVEL_LIMIT"]
BAD_COMMAND: int = _reason["BAD_COMMAND"]
INTERNAL: int = _reason["INTERNAL"]
FOREIGN_FRAME: int = _reason["FOREIGN_FRAME"]  # a frame with one of the node's own IDs that it did not send
PLANT_MODEL: int = _reason["PLANT_MODEL"]  # the machine's FMU failed: a doStep's status, an output not finite

# CONTROL_COMMAND.command
CMD_NOP: int = _command["NOP"]
CMD_ENABLE: int = _command["ENABLE"]
CMD_DISABLE: int = _command["DISABLE"]
CMD_FAULT_RESET: int = _command["FAULT_RESET"]
CMD_ESTOP: int = _command["ESTOP"]
CMD_FOLLOWING_ERROR: int = _command["FOLLOWING_ERROR"]

DAC_LIMIT_V: float = -_p.dac.signals[1].raw_min * _p.dac.signals[1].scale  # DAC_COMMAND: +-10 V (the paper's DAC)
