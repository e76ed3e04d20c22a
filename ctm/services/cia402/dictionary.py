"""The object dictionary of a CiA 402 servo in cyclic synchronous torque, and its PDO mapping.

Both ends use it: the drive's RemoteNodes (it tells canopen the type of each object it reads or
writes) and the emulated servos' LocalNodes (their defaults). Only the standard objects the
drive uses are in it, at the indices and types every CiA 402 servo has them, so it serves for
real servos too; their own PDOs are remapped by SDO, the rest disabled.
"""

from __future__ import annotations

from canopen import ObjectDictionary
from canopen.objectdictionary import INTEGER8, INTEGER16, INTEGER32, UNSIGNED8, UNSIGNED16, UNSIGNED32
from canopen.objectdictionary import ODRecord, ODVariable
from canopen.pdo import PdoMaps
from canopen.pdo.base import PDO_NOT_VALID

DEVICE_TYPE = 0x1000
CYCLE_PERIOD = 0x1006  # the SYNC period [µs], which a real servo monitors and interpolates over
CONSUMER_HEARTBEAT = 0x1016  # sub 1: the master's node id << 16 | its heartbeat time [ms]
HEARTBEAT_TIME = 0x1017
ABORT_CONNECTION = 0x6007  # what the servo does when it loses the master (its heartbeat): 1 fault, 2 disable voltage, 3 quick stop
ERROR_CODE = 0x603F
QUICK_STOP_OPTION = 0x605A  # 1, 2: stop, then SWITCH ON DISABLED; 5, 6: stop and stay in QUICK STOP ACTIVE
DISABLE_OPERATION_OPTION = 0x605C  # 1: stop, close the brake, then SWITCHED ON
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071  # [‰ of 0x6076]
MAX_TORQUE = 0x6072  # [‰ of 0x6076]: the servo clamps the target torque there
RATED_TORQUE = 0x6076  # the motor's [mN·m]
TORQUE_ACTUAL = 0x6077  # [‰ of 0x6076]
SUPPORTED_MODES = 0x6502

CIA402 = 402  # the profile, in the low half of the device type
CST = 10  # mode of operation: cyclic synchronous torque
CST_NAME = "CYCLIC SYNCHRONOUS TORQUE"  # the mode as canopen's BaseNode402 names it

# The cyclic PDOs of every node, all synchronous: taken in (RPDO) and sent (TPDO) at each SYNC.
RPDOS = ((CONTROLWORD, TARGET_TORQUE, MODES_OF_OPERATION),)  # 5 bytes
TPDOS = ((STATUSWORD, POSITION_ACTUAL, MODES_DISPLAY), (VELOCITY_ACTUAL, TORQUE_ACTUAL))  # 7 and 6 bytes
SYNCHRONOUS = 1  # transmission type: every SYNC
INTERNAL_LIMIT = 1 << 11  # statusword: the servo limits the torque (0x6072), the target is not what applies

NMT, SYNC, HEARTBEAT = 0x000, 0x080, 0x700
MASTER_ID = 0x7F  # the node id the drive's heartbeat goes out with (0x77F)
SERVO_HEARS = (0x200, 0x300, 0x400, 0x500, 0x600)  # + node id: RPDO 1–4, SDO request
SERVO_SAYS = (0x080, 0x180, 0x280, 0x380, 0x480, 0x580, 0x700)  # + node id: EMCY, TPDO 1–4, SDO response, heartbeat

_OBJECTS = (  # index, name, type, access, default
    (DEVICE_TYPE, "Device type", UNSIGNED32, "ro", 0x00020000 | CIA402),  # a servo drive
    (0x1001, "Error register", UNSIGNED8, "ro", 0),
    (CYCLE_PERIOD, "Communication cycle period", UNSIGNED32, "rw", 0),
    (HEARTBEAT_TIME, "Producer heartbeat time", UNSIGNED16, "rw", 0),
    (ERROR_CODE, "Error code", UNSIGNED16, "ro", 0),
    (ABORT_CONNECTION, "Abort connection option code", INTEGER16, "rw", 1),
    (QUICK_STOP_OPTION, "Quick stop option code", INTEGER16, "rw", 6),
    (DISABLE_OPERATION_OPTION, "Disable operation option code", INTEGER16, "rw", 1),
    (CONTROLWORD, "Controlword", UNSIGNED16, "rw", 0),
    (STATUSWORD, "Statusword", UNSIGNED16, "ro", 0),
    (MODES_OF_OPERATION, "Modes of operation", INTEGER8, "rw", 0),
    (MODES_DISPLAY, "Modes of operation display", INTEGER8, "ro", 0),
    (POSITION_ACTUAL, "Position actual value", INTEGER32, "ro", 0),
    (VELOCITY_ACTUAL, "Velocity actual value", INTEGER32, "ro", 0),
    (TARGET_TORQUE, "Target torque", INTEGER16, "rw", 0),
    (MAX_TORQUE, "Max torque", UNSIGNED16, "rw", 32767),
    (RATED_TORQUE, "Motor rated torque", UNSIGNED32, "rw", 0),
    (TORQUE_ACTUAL, "Torque actual value", INTEGER16, "ro", 0),
    (SUPPORTED_MODES, "Supported drive modes", UNSIGNED32, "ro", 1 << (CST - 1)),
)


def _variable(name: str, index: int, subindex: int, data_type: int, access: str, default: int) -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type, var.access_type, var.default = data_type, access, default
    var.pdo_mappable = index >= 0x6000
    return var


def _record(name: str, index: int, members: list[tuple[str, int, int]]) -> ODRecord:
    """A record whose sub-index 0 is its highest sub-index; `members` (name, type, default) from 1 on."""
    record = ODRecord(name, index)
    record.add_member(_variable("Highest sub-index", index, 0, UNSIGNED8, "ro", len(members)))
    for subindex, (member, data_type, default) in enumerate(members, start=1):
        record.add_member(_variable(member, index, subindex, data_type, "rw", default))
    return record


def _pdo_records(od: ObjectDictionary, kind: str, communication: int, cob_base: int, node_id: int) -> None:
    """PDOs 1–4 of one direction, disabled until a master maps them."""
    for n in range(4):
        od.add_object(_record(f"{kind} {n + 1} communication parameter", communication + n, [
            ("COB-ID", UNSIGNED32, PDO_NOT_VALID | (cob_base + 0x100 * n + node_id)),
            ("Transmission type", UNSIGNED8, SYNCHRONOUS)]))
        mapping = _record(f"{kind} {n + 1} mapping parameter", communication + 0x200 + n,
                          [(f"Mapped object {k}", UNSIGNED32, 0) for k in range(1, 9)])
        mapping[0].access_type, mapping[0].default = "rw", 0  # the number of mapped objects
        od.add_object(mapping)


def servo_dictionary(node_id: int) -> ObjectDictionary:
    od = ObjectDictionary()
    od.node_id = node_id
    for index, name, data_type, access, default in _OBJECTS:
        od.add_object(_variable(name, index, 0, data_type, access, default))
    od.add_object(_record("Consumer heartbeat time", CONSUMER_HEARTBEAT, [("Consumer heartbeat time 1", UNSIGNED32, 0)]))
    _pdo_records(od, "RPDO", 0x1400, 0x200, node_id)
    _pdo_records(od, "TPDO", 0x1800, 0x180, node_id)
    return od


def map_pdos(maps: PdoMaps, layout: tuple[tuple[int, ...], ...]) -> None:
    """`layout` into the first PDOs of `maps`, synchronous at their predefined COB-IDs; the others
    disabled. Written to the node by its `pdo.save()`."""
    for number, pdo in maps.items():
        pdo.clear()
        pdo.cob_id, pdo.trans_type = pdo.predefined_cob_id, SYNCHRONOUS
        pdo.enabled = number <= len(layout)
        for index in layout[number - 1] if pdo.enabled else ():
            pdo.add_variable(index)


def filters(cob_ids: list[int]) -> list[dict]:
    """python-can filters that let exactly these COB-IDs in: a UDP multicast bus also hears what its
    own end sends, and canopen would otherwise take those frames for the other end's."""
    return [{"can_id": cob_id, "can_mask": 0x7FF, "extended": False} for cob_id in cob_ids]


def master_hears(node_ids: list[int]) -> list[int]:
    return [base + node for node in node_ids for base in SERVO_SAYS]


def servos_hear(node_ids: list[int]) -> list[int]:
    return [NMT, SYNC, HEARTBEAT + MASTER_ID, *(base + node for node in node_ids for base in SERVO_HEARS)]
