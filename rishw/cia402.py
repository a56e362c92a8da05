"""The CiA 402 drive's object dictionary and the profile's constants, shared by the host driver
(which must describe the drive it talks to) and the emulated drive (which must be it).

Data only: canopen ObjectDictionary objects with CiA 301/402 standard objects only (a real
drive has them), the controlword commands and statusword masks of CiA 402. A drive-side sample
time (a manufacturer object such as 0x2100: the drive's microsecond clock at the SYNC that
sampled the position) is an option a configuration names, never a default.
"""

from __future__ import annotations

from canopen import objectdictionary as odm
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, ObjectDictionary

CONTROLWORD, STATUSWORD = 0x6040, 0x6041
MODES_OF_OPERATION, MODES_DISPLAY = 0x6060, 0x6061
POSITION_ACTUAL, VELOCITY_ACTUAL = 0x6064, 0x606C
TARGET_POSITION, PROFILE_VELOCITY, TARGET_VELOCITY = 0x607A, 0x6081, 0x60FF
PROFILE_ACCEL, PROFILE_DECEL, QUICK_STOP_DECEL = 0x6083, 0x6084, 0x6085
SOFTWARE_LIMITS, SUPPORTED_MODES, ERROR_CODE = 0x607D, 0x6502, 0x603F
HOMING_METHOD, HOME_OFFSET = 0x6098, 0x607C
QUICK_STOP_OPTION, DISABLE_OPERATION_OPTION, HALT_OPTION = 0x605A, 0x605C, 0x605D
SAMPLE_TIME_US = 0x2100  # the emulated drive's optional manufacturer sample-time object
PRODUCER_HEARTBEAT, CONSUMER_HEARTBEAT = 0x1017, 0x1016
DEVICE_TYPE, DEVICE_NAME, IDENTITY = 0x1000, 0x1008, 0x1018  # CiA 301: 0x1000, 0x1018.1 mandatory

MODE_PROFILE_POSITION, MODE_PROFILE_VELOCITY, MODE_HOMING = 1, 3, 6
# option codes the driver relies on (CiA 402): quick stop on the quick-stop ramp, then Switch On
# Disabled; disable operation and halt on the profile deceleration ramp
QUICK_STOP_RAMP_THEN_DISABLED, DISABLE_AFTER_RAMP, HALT_ON_PROFILE_RAMP = 2, 1, 1
HOMING_ON_CURRENT_POSITION = 35  # CiA 402 method 35: the current position is the home position

# controlword bits
CW_SWITCH_ON, CW_ENABLE_VOLTAGE, CW_QUICK_STOP, CW_ENABLE_OPERATION = 0x01, 0x02, 0x04, 0x08
CW_NEW_SET_POINT, CW_CHANGE_IMMEDIATELY, CW_FAULT_RESET, CW_HALT = 0x10, 0x20, 0x80, 0x100

# statusword: state bits and flags
SW_TARGET_REACHED, SW_SET_POINT_ACK, SW_FOLLOWING_ERROR, SW_REMOTE = 0x400, 0x1000, 0x2000, 0x200
SW_HOMING_ATTAINED = 0x1000  # bit 12 in homing mode
STATE_BITS = {  # state -> statusword bits 0-3, 5, 6 (mask 0x6F)
    "SWITCH ON DISABLED": 0x40,
    "READY TO SWITCH ON": 0x21,
    "SWITCHED ON": 0x23,
    "OPERATION ENABLED": 0x27,
    "QUICK STOP ACTIVE": 0x07,
    "FAULT REACTION ACTIVE": 0x0F,
    "FAULT": 0x08,
}
VOLTAGE_ENABLED = 0x10

ERROR_TEXT = {
    0x0000: "no error",
    0x8130: "host heartbeat lost (life guard error): the drive stopped itself",
    0x8611: "following error: the axis cannot follow its profile (jam, overload)",
    0x7320: "position sensor or limit switch: the axis hit a hard limit",
    0xFF00: "drive fault",
}

PDO_COUNT = 4


def fault_text(code: int) -> str:
    """An error code (0x603F, EMCY) as the driver reports it."""
    return f"0x{code:04X} {ERROR_TEXT.get(code, 'drive fault')}"


def _var(name: str, index: int, sub: int, dtype: int, access: str = "rw", default: int | str = 0,
         pdo: bool = False) -> ODVariable:
    v = ODVariable(name, index, sub)
    v.data_type, v.access_type, v.default, v.pdo_mappable = dtype, access, default, pdo
    return v


def object_dictionary(node_id: int, sample_time_index: int | None = None) -> ObjectDictionary:
    """The drive's dictionary: CiA 301 communication objects and CiA 402 objects; with
    sample_time_index, a manufacturer UNSIGNED32 microsecond sample time, PDO-mappable."""
    od = ObjectDictionary()
    od.node_id = node_id
    od.add_object(_var("Device type", DEVICE_TYPE, 0, odm.UNSIGNED32, "ro", 0x00020192))  # 402, servo
    od.add_object(_var("Error register", 0x1001, 0, odm.UNSIGNED8, "ro", 0))
    od.add_object(_var("Manufacturer device name", DEVICE_NAME, 0, odm.VISIBLE_STRING, "const",
                       "rishw emulated CiA 402 drive"))
    identity = ODRecord("Identity object", IDENTITY)
    for sub, name, value in ((0, "Highest sub-index supported", 4), (1, "Vendor-ID", 0), (2, "Product code", 0x402),
                             (3, "Revision number", 0x00010000), (4, "Serial number", 1)):
        identity.add_member(_var(name, IDENTITY, sub, odm.UNSIGNED8 if sub == 0 else odm.UNSIGNED32, "ro", value))
    od.add_object(identity)
    consumer = ODArray("Consumer heartbeat time", CONSUMER_HEARTBEAT)
    consumer.add_member(_var("Number of entries", CONSUMER_HEARTBEAT, 0, odm.UNSIGNED8, "ro", 1))
    consumer.add_member(_var("Consumer heartbeat time 1", CONSUMER_HEARTBEAT, 1, odm.UNSIGNED32, "rw", 0))
    od.add_object(consumer)
    od.add_object(_var("Producer heartbeat time", PRODUCER_HEARTBEAT, 0, odm.UNSIGNED16, "rw", 100))
    for n in range(PDO_COUNT):
        for comm, mapping, base, name in ((0x1400, 0x1600, 0x200, "RPDO"), (0x1800, 0x1A00, 0x180, "TPDO")):
            rec = ODRecord(f"{name}{n + 1} communication parameter", comm + n)
            rec.add_member(_var("Highest sub-index supported", comm + n, 0, odm.UNSIGNED8, "ro", 5))
            rec.add_member(_var("COB-ID", comm + n, 1, odm.UNSIGNED32, "rw",
                                (base + n * 0x100 + node_id) | (0x80000000 if n else 0)))
            rec.add_member(_var("Transmission type", comm + n, 2, odm.UNSIGNED8, "rw", 255 if name == "RPDO" else 1))
            rec.add_member(_var("Inhibit time", comm + n, 3, odm.UNSIGNED16, "rw", 0))
            rec.add_member(_var("Event timer", comm + n, 5, odm.UNSIGNED16, "rw", 0))
            od.add_object(rec)
            mp = ODRecord(f"{name}{n + 1} mapping parameter", mapping + n)
            mp.add_member(_var("Number of mapped objects", mapping + n, 0, odm.UNSIGNED8, "rw", 0))
            for s in range(1, 9):
                mp.add_member(_var(f"Mapping entry {s}", mapping + n, s, odm.UNSIGNED32, "rw", 0))
            od.add_object(mp)
    od[0x1A00][0].default, od[0x1A00][1].default = 1, (STATUSWORD << 16) | 0x10
    od.add_object(_var("Error code", ERROR_CODE, 0, odm.UNSIGNED16, "ro", 0, True))
    od.add_object(_var("Controlword", CONTROLWORD, 0, odm.UNSIGNED16, "rw", 0, True))
    od.add_object(_var("Statusword", STATUSWORD, 0, odm.UNSIGNED16, "ro", 0x0250, True))
    od.add_object(_var("Modes of operation", MODES_OF_OPERATION, 0, odm.INTEGER8, "rw", 0, True))
    od.add_object(_var("Modes of operation display", MODES_DISPLAY, 0, odm.INTEGER8, "ro", 0, True))
    od.add_object(_var("Position actual value", POSITION_ACTUAL, 0, odm.INTEGER32, "ro", 0, True))
    od.add_object(_var("Velocity actual value", VELOCITY_ACTUAL, 0, odm.INTEGER32, "ro", 0, True))
    od.add_object(_var("Target position", TARGET_POSITION, 0, odm.INTEGER32, "rw", 0, True))
    limits = ODArray("Software position limit", SOFTWARE_LIMITS)
    limits.add_member(_var("Number of entries", SOFTWARE_LIMITS, 0, odm.UNSIGNED8, "ro", 2))
    limits.add_member(_var("Min position limit", SOFTWARE_LIMITS, 1, odm.INTEGER32, "rw", -(2**31)))
    limits.add_member(_var("Max position limit", SOFTWARE_LIMITS, 2, odm.INTEGER32, "rw", 2**31 - 1))
    od.add_object(limits)
    od.add_object(_var("Profile velocity", PROFILE_VELOCITY, 0, odm.UNSIGNED32, "rw", 0, True))
    od.add_object(_var("Profile acceleration", PROFILE_ACCEL, 0, odm.UNSIGNED32, "rw", 0))
    od.add_object(_var("Profile deceleration", PROFILE_DECEL, 0, odm.UNSIGNED32, "rw", 0))
    od.add_object(_var("Quick stop deceleration", QUICK_STOP_DECEL, 0, odm.UNSIGNED32, "rw", 0))
    od.add_object(_var("Target velocity", TARGET_VELOCITY, 0, odm.INTEGER32, "rw", 0, True))
    od.add_object(_var("Homing method", HOMING_METHOD, 0, odm.INTEGER8, "rw", HOMING_ON_CURRENT_POSITION))
    od.add_object(_var("Home offset", HOME_OFFSET, 0, odm.INTEGER32, "rw", 0))
    od.add_object(_var("Supported drive modes", SUPPORTED_MODES, 0, odm.UNSIGNED32, "ro", 0x25))  # PP, PV, HM
    od.add_object(_var("Quick stop option code", QUICK_STOP_OPTION, 0, odm.INTEGER16, "rw", 2))
    od.add_object(_var("Disable operation option code", DISABLE_OPERATION_OPTION, 0, odm.INTEGER16, "rw", 1))
    od.add_object(_var("Halt option code", HALT_OPTION, 0, odm.INTEGER16, "rw", 1))
    if sample_time_index is not None:
        od.add_object(_var("Sample time", sample_time_index, 0, odm.UNSIGNED32, "ro", 0, True))
    return od


def state_of(statusword: int) -> str:
    for name, bits in STATE_BITS.items():
        mask = 0x4F if name in ("SWITCH ON DISABLED", "FAULT", "FAULT REACTION ACTIVE") else 0x6F
        if statusword & mask == bits:
            return name
    return "NOT READY TO SWITCH ON"
