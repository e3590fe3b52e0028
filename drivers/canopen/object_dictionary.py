"""The object dictionary of a Faulhaber MCBL 300x CF motor controller, built in code.

Only the objects endoscan uses are described; the vendor's EDS is not shipped, so the dictionary the master and the
simulated controller share is reviewed here like any other code. The CF controllers have fixed PDO maps (FIXED_PDOS):
the master reads the controller's maps back by SDO at bring-up and refuses a controller whose maps differ, rather
than trusting this table blindly.

There is deliberately no heartbeat object (0x1017): these controllers are supervised by node guarding
(0x100C guard time, 0x100D life time factor).
"""

from __future__ import annotations

from dataclasses import dataclass

from canopen import ObjectDictionary
from canopen.objectdictionary import (
    INTEGER8,
    INTEGER32,
    UNSIGNED8,
    UNSIGNED16,
    UNSIGNED32,
    VISIBLE_STRING,
    ODRecord,
    ODVariable,
)
from canopen.variable import Variable

DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
DEVICE_NAME = 0x1008
SOFTWARE_VERSION = 0x100A
GUARD_TIME = 0x100C
LIFE_TIME_FACTOR = 0x100D
IDENTITY = 0x1018
FAULHABER_COMMAND = 0x2301
FAULHABER_RESULT = 0x2302
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C

#: Sub-indices of the FAULHABER command (0x2301) and result (0x2302) records, in PDO byte order.
COMMAND_CODE_SUBINDEX = 1
COMMAND_ARGUMENT_SUBINDEX = 2
RESULT_STATUS_SUBINDEX = 3

#: 0x6060 value that hands the drive to the FAULHABER command set (SOR, APCMOD, ...).
FAULHABER_MODE = -1
#: Modes of operation the controller accepts in 0x6060; any other value is refused with an SDO abort.
SUPPORTED_MODES = (FAULHABER_MODE, 1, 3, 6)
#: Low 16 bits of 0x1000: the CiA device profile number the master insists on.
CIA402_PROFILE = 402
#: 0x1000 of a CiA 402 servo drive.
DEVICE_TYPE_SERVO_DRIVE = 0x0002_0000 | CIA402_PROFILE
FAULHABER_VENDOR_ID = 0x0000_0147

_ASYNCHRONOUS = 255


@dataclass(frozen=True, slots=True)
class PdoLayout:
    """One fixed PDO of the controller: number 1..4 in its direction and the mapped (index, subindex, bits)."""

    number: int
    transmit: bool
    entries: tuple[tuple[int, int, int], ...]

    @property
    def communication_index(self) -> int:
        return (0x1800 if self.transmit else 0x1400) + self.number - 1

    @property
    def mapping_index(self) -> int:
        return (0x1A00 if self.transmit else 0x1600) + self.number - 1

    def cob_id(self, node_id: int) -> int:
        """The pre-defined connection set: TxPDOn at 0x80 + n * 0x100, RxPDOn at 0x100 + n * 0x100, plus the node id."""
        return (0x80 if self.transmit else 0x100) + self.number * 0x100 + node_id


RXPDO_CONTROLWORD = PdoLayout(1, False, ((CONTROLWORD, 0, 16),))
RXPDO_COMMAND = PdoLayout(
    2, False, ((FAULHABER_COMMAND, COMMAND_CODE_SUBINDEX, 8), (FAULHABER_COMMAND, COMMAND_ARGUMENT_SUBINDEX, 32))
)
TXPDO_STATUSWORD = PdoLayout(1, True, ((STATUSWORD, 0, 16),))
TXPDO_RESULT = PdoLayout(
    2,
    True,
    (
        (FAULHABER_RESULT, COMMAND_CODE_SUBINDEX, 8),
        (FAULHABER_RESULT, COMMAND_ARGUMENT_SUBINDEX, 32),
        (FAULHABER_RESULT, RESULT_STATUS_SUBINDEX, 8),
    ),
)
FIXED_PDOS = (RXPDO_CONTROLWORD, RXPDO_COMMAND, TXPDO_STATUSWORD, TXPDO_RESULT)


@dataclass(frozen=True, slots=True)
class ControllerIdentity:
    """What a controller says it is: 0x1000, 0x1018 and the name and firmware strings 0x1008 / 0x100A."""

    device_type: int
    vendor_id: int
    product_code: int
    revision: int
    serial_number: int
    device_name: str
    software_version: str


def integer_value(variable: Variable) -> int:
    """The value of an integer object (a PDO entry or an SDO variable) as an int.

    canopen types a raw value as whatever any data type could hold (int, float, str or bytes); the objects read
    this way are integers in this dictionary, so anything else means the dictionary and the code disagree.
    """
    return _as_integer(variable.raw, variable.od)


def decode_integer(od: ODVariable, data: bytes) -> int:
    """An integer object's value from its encoded bytes (an SDO write), checked as integer_value() checks."""
    return _as_integer(od.decode_raw(data), od)


def _as_integer(value: object, od: ODVariable) -> int:
    if not isinstance(value, int):
        raise TypeError(f"{od.name} (0x{od.index:04X}:{od.subindex:02X}) holds {value!r}, not an integer")
    return value


def _variable(
    name: str,
    index: int,
    subindex: int,
    data_type: int,
    access: str,
    default: int | None = None,
    mappable: bool = False,
) -> ODVariable:
    variable = ODVariable(name, index, subindex)
    variable.data_type = data_type
    variable.access_type = access
    variable.default = default
    variable.pdo_mappable = mappable
    return variable


def _record(name: str, index: int, members: list[ODVariable]) -> ODRecord:
    record = ODRecord(name, index)
    record.add_member(_variable("Highest sub-index supported", index, 0, UNSIGNED8, "const", len(members)))
    for member in members:
        record.add_member(member)
    return record


def _pdo_objects(layout: PdoLayout, node_id: int) -> tuple[ODRecord, ODRecord]:
    direction = "TxPDO" if layout.transmit else "RxPDO"
    com_index = layout.communication_index
    communication = _record(
        f"{direction}{layout.number} communication parameter",
        com_index,
        [
            _variable("COB-ID", com_index, 1, UNSIGNED32, "ro", layout.cob_id(node_id)),
            _variable("Transmission type", com_index, 2, UNSIGNED8, "ro", _ASYNCHRONOUS),
        ],
    )
    map_index = layout.mapping_index
    mapping = _record(
        f"{direction}{layout.number} mapping parameter",
        map_index,
        [
            _variable(f"Mapped object {k}", map_index, k, UNSIGNED32, "const", (index << 16) | (subindex << 8) | bits)
            for k, (index, subindex, bits) in enumerate(layout.entries, start=1)
        ],
    )
    return communication, mapping


def build_object_dictionary(node_id: int) -> ObjectDictionary:
    """The dictionary of the controller at node_id (the PDO COB-IDs depend on it)."""
    if not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node id must be 1..127, not {node_id}")
    od = ObjectDictionary()
    od.node_id = node_id
    od.add_object(_variable("Device type", DEVICE_TYPE, 0, UNSIGNED32, "ro"))
    od.add_object(_variable("Error register", ERROR_REGISTER, 0, UNSIGNED8, "ro"))
    od.add_object(_variable("Manufacturer device name", DEVICE_NAME, 0, VISIBLE_STRING, "const"))
    od.add_object(_variable("Manufacturer software version", SOFTWARE_VERSION, 0, VISIBLE_STRING, "const"))
    od.add_object(_variable("Guard time", GUARD_TIME, 0, UNSIGNED16, "rw", 0))
    od.add_object(_variable("Life time factor", LIFE_TIME_FACTOR, 0, UNSIGNED8, "rw", 0))
    od.add_object(
        _record(
            "Identity object",
            IDENTITY,
            [
                _variable("Vendor-ID", IDENTITY, 1, UNSIGNED32, "ro"),
                _variable("Product code", IDENTITY, 2, UNSIGNED32, "ro"),
                _variable("Revision number", IDENTITY, 3, UNSIGNED32, "ro"),
                _variable("Serial number", IDENTITY, 4, UNSIGNED32, "ro"),
            ],
        )
    )
    od.add_object(
        _record(
            "FAULHABER command",
            FAULHABER_COMMAND,
            [
                _variable("Command", FAULHABER_COMMAND, COMMAND_CODE_SUBINDEX, UNSIGNED8, "rw", 0, mappable=True),
                _variable("Argument", FAULHABER_COMMAND, COMMAND_ARGUMENT_SUBINDEX, INTEGER32, "rw", 0, mappable=True),
            ],
        )
    )
    od.add_object(
        _record(
            "FAULHABER result",
            FAULHABER_RESULT,
            [
                _variable("Command", FAULHABER_RESULT, COMMAND_CODE_SUBINDEX, UNSIGNED8, "ro", mappable=True),
                _variable("Value", FAULHABER_RESULT, COMMAND_ARGUMENT_SUBINDEX, INTEGER32, "ro", mappable=True),
                _variable("Status", FAULHABER_RESULT, RESULT_STATUS_SUBINDEX, INTEGER8, "ro", mappable=True),
            ],
        )
    )
    for layout in FIXED_PDOS:
        for obj in _pdo_objects(layout, node_id):
            od.add_object(obj)
    od.add_object(_variable("Controlword", CONTROLWORD, 0, UNSIGNED16, "rw", 0, mappable=True))
    od.add_object(_variable("Statusword", STATUSWORD, 0, UNSIGNED16, "ro", mappable=True))
    od.add_object(_variable("Modes of operation", MODES_OF_OPERATION, 0, INTEGER8, "rw", FAULHABER_MODE))
    od.add_object(_variable("Modes of operation display", MODES_OF_OPERATION_DISPLAY, 0, INTEGER8, "ro"))
    od.add_object(_variable("Position actual value", POSITION_ACTUAL, 0, INTEGER32, "ro", mappable=True))
    od.add_object(_variable("Velocity actual value", VELOCITY_ACTUAL, 0, INTEGER32, "ro", mappable=True))
    return od
