"""CiA 301 / CiA 402 numbers of the profile, shared by the master (``hilservo``) and the emulated device.

Two device kinds: the dual-axis node (``dbc/hilservo_cia402.eds``; axis 2's profile objects at the CiA 402
multi-axis offset +0x800) and the single-axis node (``dbc/hilservo_cia402_axis.eds``), one per axis.
"""

from __future__ import annotations

AXIS_OFFSET = 0x800
DEFAULT_NODE_ID = 1
DEVICE_TYPE = 0x00020192  # 0x192 = 402 (drive profile), 0x0002 in the type bits: servo drive
CYCLE_PERIOD_US = 400  # 0x1006, the paper's 0.4 ms
SYNC_OVERFLOW = 240  # 0x1019 as hilservo's master writes it: the SYNC carries a counter 1..240
SYNC_OVERFLOW_DEFAULT = 0  # 0x1019's CiA 301 default: a SYNC without counter (0 bytes)
HEARTBEAT_MS = 100  # 0x1017
HEARTBEAT_CONSUMERS = 4  # 0x1016 sub 1..4: (node ID << 16) | time in ms
ERROR_HISTORY = 8  # 0x1003 sub 1..8: the latest EMCY codes, newest first (CiA 301 pre-defined error field)
MODE_CSP, MODE_CSV, MODE_CST = 8, 9, 10  # 0x6060: cyclic synchronous position, velocity, torque
MODES_SUPPORTED = (MODE_CSP, MODE_CSV, MODE_CST)
MODE_BITS = {MODE_CSP: 1 << 7, MODE_CSV: 1 << 8, MODE_CST: 1 << 9}  # 0x6502 (CiA 402)
SUPPORTED_MODES = MODE_BITS[MODE_CST]  # what hilservo's master needs
ALL_SUPPORTED_MODES = MODE_BITS[MODE_CSP] | MODE_BITS[MODE_CSV] | MODE_BITS[MODE_CST]
FOLLOWING_ERROR_WINDOW_COUNTS = 5000  # 0x6065 default: 5 mm of the 1 um encoder (0xFFFFFFFF: off)
RATED_TORQUE_PER_MILLE = 1000
DEFAULT_VOLTS_AT_RATED = 10.0  # 1000 per mille of rated torque = the amplifier's 10 V (configurable)
TORQUE_SCALE_INDEX = 0x2000  # manufacturer object: mV of amplifier command at 1000 per mille

# objects of axis 1 (add AXIS_OFFSET for axis 2)
ERROR_CODE, CONTROLWORD, STATUSWORD = 0x603F, 0x6040, 0x6041
QUICK_STOP_OPTION = 0x605A
MODES, MODES_DISPLAY = 0x6060, 0x6061
POSITION_ACTUAL = 0x6064
TARGET_TORQUE, MAX_TORQUE, TORQUE_ACTUAL, RATED_TORQUE = 0x6071, 0x6072, 0x6077, 0x6076
TARGET_POSITION, TARGET_VELOCITY, VELOCITY_ACTUAL = 0x607A, 0x60FF, 0x606C  # counts, counts/s
FOLLOWING_ERROR_WINDOW, FOLLOWING_ERROR_ACTUAL = 0x6065, 0x60F4  # counts
SUPPORTED_DRIVE_MODES = 0x6502
SERVO_GAINS = 0x2100  # manufacturer record: the drive's own loops in CSP/CSV (firmware_sim.servo_loop)
SERVO_KP, SERVO_KV, SERVO_TI, SERVO_VFF = 1, 2, 3, 4  # its sub-indices (units: the EDS)


def axis_index(index: int, axis: int) -> int:
    return index + AXIS_OFFSET * axis


# COB-IDs (CiA 301 predefined connection set)
NMT, SYNC_ID = 0x000, 0x080
EMCY_BASE, TPDO1, RPDO1, TPDO2, RPDO2 = 0x080, 0x180, 0x200, 0x280, 0x300
SDO_TX, SDO_RX, HEARTBEAT = 0x580, 0x600, 0x700

# NMT commands and states (the heartbeat's byte)
NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 0x01, 0x02, 0x80, 0x81, 0x82
BOOTUP, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F

# controlword commands (CiA 402, bits 7, 3, 2, 1, 0)
CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION = 0x06, 0x07, 0x0F
CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_DISABLE_OPERATION, CW_FAULT_RESET = 0x00, 0x02, 0x07, 0x80

# the state machine's states and their statusword patterns (mask, value)
NOT_READY, SWITCH_ON_DISABLED, READY_TO_SWITCH_ON, SWITCHED_ON = "NOT_READY", "SWITCH_ON_DISABLED", \
    "READY_TO_SWITCH_ON", "SWITCHED_ON"
OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE, FAULT = "OPERATION_ENABLED", "QUICK_STOP_ACTIVE", \
    "FAULT_REACTION_ACTIVE", "FAULT"
STATUS = {NOT_READY: (0x4F, 0x00), SWITCH_ON_DISABLED: (0x4F, 0x40), READY_TO_SWITCH_ON: (0x6F, 0x21),
          SWITCHED_ON: (0x6F, 0x23), OPERATION_ENABLED: (0x6F, 0x27), QUICK_STOP_ACTIVE: (0x6F, 0x07),
          FAULT_REACTION_ACTIVE: (0x4F, 0x0F), FAULT: (0x4F, 0x08)}
SW_VOLTAGE_ENABLED, SW_REMOTE, SW_FAULT = 1 << 4, 1 << 9, 1 << 3


def state_of(statusword: int) -> str:
    """The state a statusword shows (CiA 402 table 30), or "UNKNOWN"."""
    for state in (FAULT_REACTION_ACTIVE, FAULT, SWITCH_ON_DISABLED, NOT_READY, READY_TO_SWITCH_ON, SWITCHED_ON,
                  OPERATION_ENABLED, QUICK_STOP_ACTIVE):
        mask, value = STATUS[state]
        if statusword & mask == value:
            return state
    return "UNKNOWN"


def statusword(state: str) -> int:
    word = STATUS[state][1] | SW_REMOTE
    if state in (SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE):
        word |= SW_VOLTAGE_ENABLED
    return word


# EMCY error codes (CiA 301 / CiA 402) by the drive's fault reason (the DBC profile's names)
ERROR_CODES = {"NONE": 0x0000, "WATCHDOG": 0x8250, "ESTOP": 0x9000, "FOLLOWING_ERROR": 0x8611,
               "TRAVEL_LIMIT": 0x8612, "BAD_COMMAND": 0x8210, "INTERNAL": 0x6100,
               "FOREIGN_FRAME": 0x8150, "PLANT_MODEL": 0xFF00}
SYNC_LENGTH_ERROR, HEARTBEAT_ERROR, MAPPING_ERROR = 0x8240, 0x8130, 0x8200
ERROR_TEXT = {0x8250: "RPDO timeout (SYNC or target torque lost)", 0x8240: "unexpected SYNC data length",
              0x8130: "life guard or heartbeat error", 0x8200: "protocol error (PDO mapping)",
              0x9000: "external error (e-stop)",
              0x8611: "following error", 0x8612: "reference limit (travel)", 0x8210: "PDO not processed",
              0x6100: "internal software", 0x8150: "CAN-ID collision (a frame with this node's ID it did not send)",
              0xFF00: "device specific: the machine's model (FMU) failed", 0x0000: "no error"}
ERROR_REGISTER_GENERIC, ERROR_REGISTER_COMMUNICATION = 0x01, 0x10


def volts_to_per_mille(volts: float, volts_at_rated: float = DEFAULT_VOLTS_AT_RATED) -> int:
    """Target torque (0x6071, INT16 per mille of rated) for an amplifier command in volts, rounded and
    limited to +-1000 (the amplifier's +-10 V at the default scale)."""
    raw = round(volts * RATED_TORQUE_PER_MILLE / volts_at_rated)
    return max(-RATED_TORQUE_PER_MILLE, min(RATED_TORQUE_PER_MILLE, raw))


def per_mille_to_volts(per_mille: int, volts_at_rated: float = DEFAULT_VOLTS_AT_RATED) -> float:
    return per_mille * volts_at_rated / RATED_TORQUE_PER_MILLE
