"""The object dictionary of a Faulhaber MCBL 3002 S CF motor controller, read from an EDS file.

CANopen users describe a device by its EDS, so the dictionary is not built in code: canopen.import_od reads the
project's own EDS (eds/MCBL3002S_CF.eds, written from the controller's CANopen facts) or the vendor's, if [can]
eds_file points to it. The master and the simulated controllers load the same file. The CF controllers' PDO maps are
fixed: the master reads the controller's maps back by SDO at bring-up and refuses a controller whose maps differ from
the ones the EDS declares (pdo_layouts), so a wrong EDS or a different controller stops bring-up.

There is no heartbeat object (0x1017): these controllers are supervised by node guarding (0x100C guard time,
0x100D life time factor).
"""

from __future__ import annotations

import configparser
from dataclasses import dataclass
from pathlib import Path

import canopen
from canopen import ObjectDictionary
from canopen.objectdictionary import ODRecord, ODVariable
from canopen.variable import Variable

#: The EDS shipped with endoscan, used unless [can] eds_file names another.
SHIPPED_EDS = Path(__file__).parent / "eds" / "MCBL3002S_CF.eds"

DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
DEVICE_NAME = 0x1008
SOFTWARE_VERSION = 0x100A
GUARD_TIME = 0x100C
LIFE_TIME_FACTOR = 0x100D
IDENTITY = 0x1018
FAULHABER_COMMAND = 0x2301
FAULHABER_RESULT = 0x2302
FAULT_CONFIGURATION = 0x2320
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C

#: Sub-indices of the FAULHABER command record 0x2301 (RxPDO2; 0x2301:01 is echoed in TxPDO2) and result 0x2302.
COMMAND_CODE_SUBINDEX = 1
COMMAND_ARGUMENT_SUBINDEX = 2
RESULT_VALUE_SUBINDEX = 1
RESULT_ERROR_SUBINDEX = 2
#: 0x2320:03: the errors that switch the drive to FAULT (0, the default: an EMCY only, the drive stays enabled).
FAULT_SWITCHES_SUBINDEX = 3

#: 0x6060 value that hands the drive to the FAULHABER command set (SOR, APCMOD, ...).
FAULHABER_MODE = -1
#: Modes of operation the controller accepts in 0x6060; any other value is refused with an SDO abort.
SUPPORTED_MODES = (FAULHABER_MODE, 1, 3, 6)
#: Low 16 bits of 0x1000: the CiA device profile number the master insists on.
CIA402_PROFILE = 402
FAULHABER_VENDOR_ID = 0x0000_0147

#: The PDOs endoscan uses, by (transmit, number): the statusword / controlword and the FAULHABER command channel.
USED_PDOS = ((False, 1), (False, 2), (True, 1), (True, 2))


class EdsError(ValueError):
    """An EDS file that cannot be read or lacks what endoscan needs; the message names the file."""


@dataclass(frozen=True, slots=True)
class PdoLayout:
    """One fixed PDO as the EDS declares it: number 1..4 in its direction, COB-ID and mapped (index, subindex, bits)."""

    number: int
    transmit: bool
    cob_id: int
    entries: tuple[tuple[int, int, int], ...]

    @property
    def name(self) -> str:
        return f"{'TxPDO' if self.transmit else 'RxPDO'}{self.number}"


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


def load_object_dictionary(node_id: int, eds_path: Path | None = None) -> ObjectDictionary:
    """The dictionary of the controller at node_id ($NODEID in the EDS's COB-IDs) from eds_path or the shipped EDS.

    EdsError naming the file when it is missing, does not parse, or lacks an object endoscan uses.
    """
    if not 1 <= node_id <= 127:
        raise ValueError(f"CANopen node id must be 1..127, not {node_id}")
    path = eds_path or SHIPPED_EDS
    if not path.is_file():
        raise EdsError(f"EDS file {path}: no such file")
    try:
        od = canopen.import_od(str(path), node_id)
    except (configparser.Error, ValueError, KeyError, UnicodeDecodeError) as error:
        raise EdsError(f"EDS file {path}: cannot be parsed: {error}") from None
    _check_objects(od, path)
    return od


def _check_objects(od: ObjectDictionary, path: Path) -> None:
    required = [
        (DEVICE_TYPE, 0),
        (IDENTITY, 1),
        (GUARD_TIME, 0),
        (LIFE_TIME_FACTOR, 0),
        (FAULHABER_COMMAND, COMMAND_CODE_SUBINDEX),
        (FAULHABER_COMMAND, COMMAND_ARGUMENT_SUBINDEX),
        (FAULHABER_RESULT, RESULT_VALUE_SUBINDEX),
        (FAULHABER_RESULT, RESULT_ERROR_SUBINDEX),
        (FAULT_CONFIGURATION, FAULT_SWITCHES_SUBINDEX),
        (CONTROLWORD, 0),
        (STATUSWORD, 0),
        (MODES_OF_OPERATION, 0),
        (MODES_OF_OPERATION_DISPLAY, 0),
    ]
    for transmit, number in USED_PDOS:
        base = (0x1800, 0x1A00) if transmit else (0x1400, 0x1600)
        required += [(base[0] + number - 1, 1), (base[1] + number - 1, 0)]
    for index, subindex in required:
        if _entry(od, index, subindex) is None:
            raise EdsError(f"EDS file {path}: object 0x{index:04X}:{subindex:02X} is missing")


def _entry(od: ObjectDictionary, index: int, subindex: int) -> ODVariable | None:
    if index not in od:
        return None
    obj = od[index]
    if isinstance(obj, ODVariable):
        return obj if subindex == 0 else None
    return obj[subindex] if subindex in obj else None


def pdo_layouts(od: ObjectDictionary) -> tuple[PdoLayout, ...]:
    """The fixed maps of the PDOs endoscan uses, as the EDS declares them (default values of 0x14xx-0x1Axx)."""
    layouts = []
    for transmit, number in USED_PDOS:
        com_index = (0x1800 if transmit else 0x1400) + number - 1
        map_index = (0x1A00 if transmit else 0x1600) + number - 1
        mapping = od[map_index]
        assert isinstance(mapping, ODRecord)
        count = _default_int(mapping[0])
        entries = []
        for k in range(1, count + 1):
            value = _default_int(mapping[k])
            entries.append((value >> 16, (value >> 8) & 0xFF, value & 0xFF))
        cob_id = _default_int(od[com_index][1]) & 0x7FF  # type: ignore[index]
        layouts.append(PdoLayout(number, transmit, cob_id, tuple(entries)))
    return tuple(layouts)


def declared_integer(od: ObjectDictionary, index: int, subindex: int = 0) -> int:
    """The integer default value the EDS declares for index:subindex (EdsError if it declares none)."""
    entry = _entry(od, index, subindex)
    if entry is None:
        raise EdsError(f"the EDS has no object 0x{index:04X}:{subindex:02X}")
    return _default_int(entry)


def declared_string(od: ObjectDictionary, index: int) -> str:
    """The string default value the EDS declares for a VISIBLE_STRING variable (empty if none)."""
    entry = _entry(od, index, 0)
    return entry.default if entry is not None and isinstance(entry.default, str) else ""


def _default_int(od: ODVariable) -> int:
    if not isinstance(od.default, int):
        raise EdsError(f"{od.name} (0x{od.index:04X}:{od.subindex:02X}) has no integer default value in the EDS")
    return od.default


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
