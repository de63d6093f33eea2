"""Object dictionary of an EPOS-like CiA 402 drive, and the PDO layout the bridge uses.

:func:`make_od` builds the dictionary both ends load: the virtual drive serves it, the
bridge's ``RemoteNode`` uses it to encode SDO and PDO traffic (for a real drive, give the
bridge the vendor's EDS instead; the indices below are standard CiA 301/402 ones, plus the
EPOS current-mode objects 0x2030 and 0x6078 in mA). :func:`write_eds` exports it as an
EDS file, with the COB-IDs relative to ``$NODEID``.

Communication objects: 0x1000 device type, 0x1001 error register, 0x1005 COB-ID SYNC,
0x1006 communication cycle period, 0x1014 COB-ID EMCY, 0x1016 consumer heartbeat time,
0x1017 producer heartbeat time, 0x1018 identity, RPDO 1-4 (0x1400-0x1403 communication,
0x1600-0x1603 mapping), TPDO 1-4 (0x1800-0x1803, 0x1A00-0x1A03).

Device profile: 0x603F error code, 0x6040 controlword, 0x6041 statusword, 0x605A quick
stop option code, 0x6060/0x6061 modes of operation (display), 0x6064 position actual,
0x606C velocity actual, 0x6071 target torque, 0x6072 max torque, 0x6075 motor rated
current, 0x6076 motor rated torque, 0x6077 torque actual, 0x6502 supported drive modes.

PDO layout (:data:`PDO_LAYOUT`), all synchronous (transmission type 1: RPDOs are applied
at the next SYNC, TPDOs answer every SYNC)::

    RPDO1 0x200+id  controlword 0x6040 (16) | target torque 0x6071 (16)    [mode 'cst']
                    controlword 0x6040 (16) | current set value 0x2030 (16) [mode 'current']
    TPDO1 0x180+id  statusword 0x6041 (16) | position actual 0x6064 (32) |
                    torque actual 0x6077 (16)  [or current actual 0x6078 (16)]
    TPDO2 0x280+id  velocity actual 0x606C (32) | modes of operation display 0x6061 (8)
"""
from __future__ import annotations

import struct

from canopen.objectdictionary import ODArray, ODRecord, ODVariable, ObjectDictionary
from canopen.objectdictionary import datatypes as dt

# ------------------------------------------------------------------------- indices
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COB_ID_SYNC = 0x1005
COMM_CYCLE_PERIOD = 0x1006
COB_ID_EMCY = 0x1014
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
IDENTITY = 0x1018
RPDO_COMM, RPDO_MAP = 0x1400, 0x1600
TPDO_COMM, TPDO_MAP = 0x1800, 0x1A00
CURRENT_SETPOINT = 0x2030        # EPOS "current mode setting value", INT16 mA
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
RATED_CURRENT = 0x6075
RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
CURRENT_ACTUAL = 0x6078          # EPOS: INT16 mA (CiA 402 would be per mille)
SUPPORTED_MODES = 0x6502
HOME_OFFSET = 0x607C             # INT32 counts the drive gives the home position
HOMING_METHOD = 0x6098           # INT8 (CiA 402; Maxon's hard-stop methods are negative)
HOMING_SPEEDS = 0x6099           # :1 switch search, :2 zero search, in 0x606C units
HOMING_CURRENT_THRESHOLD = 0x2080   # EPOS: UNSIGNED16 mA, hard-stop detection
#: statusword bits of homing mode, and EPOS's "position referenced to home position"
SW_HOMING_ATTAINED = 1 << 12
SW_HOMING_ERROR = 1 << 13
SW_REFERENCED = 1 << 15
#: controlword bit 4 in homing mode: homing operation start (rising edge)
CW_HOMING_START = 1 << 4

#: Modes of operation (0x6060) the drive accepts.
MODE_NONE = 0
MODE_CST = 10                    # cyclic synchronous torque
MODE_CURRENT = -3                # EPOS current mode
MODE_HOMING = 6                  # CiA 402 homing mode
SUPPORTED_MODE_VALUES = (MODE_NONE, MODE_CST, MODE_CURRENT, MODE_HOMING)
TORQUE_MODES = {'cst': MODE_CST, 'current': MODE_CURRENT}

#: CiA 402 device type: profile 402, servo drive.
DEVICE_TYPE_402 = 0x00020192
#: Maxon's CiA vendor id; product code is ours (a virtual "EPOS-like" drive).
VENDOR_ID = 0x000000FB
PRODUCT_CODE = 0x0000_0402
N_PDO = 4

#: PDO mapping per torque mode: (RPDO maps, TPDO maps), each a list of (index, bits).
PDO_LAYOUT = {
    'cst': ([[(CONTROLWORD, 16), (TARGET_TORQUE, 16)]],
            [[(STATUSWORD, 16), (POSITION_ACTUAL, 32), (TORQUE_ACTUAL, 16)],
             [(VELOCITY_ACTUAL, 32), (MODES_DISPLAY, 8)]]),
    'current': ([[(CONTROLWORD, 16), (CURRENT_SETPOINT, 16)]],
                [[(STATUSWORD, 16), (POSITION_ACTUAL, 32), (CURRENT_ACTUAL, 16)],
                 [(VELOCITY_ACTUAL, 32), (MODES_DISPLAY, 8)]]),
}


#: struct codes of the PDO-mappable integer types (CANopen is little-endian)
_STRUCT_CODES = {dt.INTEGER8: 'b', dt.UNSIGNED8: 'B', dt.INTEGER16: 'h', dt.UNSIGNED16: 'H',
                 dt.INTEGER32: 'i', dt.UNSIGNED32: 'I'}


def pdo_struct(entries, od) -> struct.Struct:
    """The bytes of one PDO of ``entries`` (``[(index, bits), ...]`` for sub-index 0, or
    ``[(index, subindex, bits), ...]``, in mapping order) with the data types of ``od`` (a
    ``canopen.ObjectDictionary``, ours or a vendor's EDS): a little-endian
    ``struct.Struct`` with one field per entry.

    The bridge packs and unpacks its cyclic PDOs with it (python-canopen's per-variable
    encoding cost tens of microseconds a frame); the bytes are the ones python-canopen's
    ``PdoMap`` gives. Raises ``ValueError`` naming the object when its type is not a
    whole-byte integer of ``bits``.
    """
    codes = []
    for entry in entries:
        index, sub, bits = entry if len(entry) == 3 else (entry[0], 0, entry[1])
        var = od[index]
        if not isinstance(var, ODVariable):
            var = var[sub]
        code = _STRUCT_CODES.get(getattr(var, 'data_type', None))
        if code is None or struct.calcsize(code) * 8 != bits:
            raise ValueError(f'PDO entry 0x{index:04X}:{sub} ({getattr(var, "name", "?")}): '
                             f'{bits} bits of data type {getattr(var, "data_type", None)} '
                             f'is not a whole-byte integer the cyclic codec handles')
        codes.append(code)
    return struct.Struct('<' + ''.join(codes))


def _var(name, index, subindex, data_type, access='rw', default=None, mappable=False,
         unit='', description='', default_raw=None, minimum=None, maximum=None):
    v = ODVariable(name, index, subindex)
    v.data_type = data_type
    v.access_type = access
    v.default = default
    v.pdo_mappable = mappable
    v.unit = unit
    v.description = description
    v.min = minimum
    v.max = maximum
    if default_raw is not None:
        v.default_raw = default_raw
        v.relative = '$NODEID' in default_raw
    return v


def _record(name, index, members):
    r = ODRecord(name, index)
    for m in members:
        r.add_member(m)
    return r


def _pdo_comm(index, name, cob_id, node_id, tpdo, enabled):
    cob = cob_id + node_id if enabled else (cob_id + node_id) | 0x80000000
    raw = f'$NODEID+0x{cob_id:X}' if enabled else f'$NODEID+0x{0x80000000 | cob_id:X}'
    subs = [
        _var('Highest sub-index supported', index, 0, dt.UNSIGNED8, 'const', 6 if tpdo else 5),
        _var('COB-ID', index, 1, dt.UNSIGNED32, 'rw', cob, default_raw=raw),
        _var('Transmission type', index, 2, dt.UNSIGNED8, 'rw', 1),
        _var('Inhibit time', index, 3, dt.UNSIGNED16, 'rw', 0, unit='100 us'),
        _var('Event timer', index, 5, dt.UNSIGNED16, 'rw', 0, unit='ms'),
    ]
    if tpdo:
        subs.append(_var('SYNC start value', index, 6, dt.UNSIGNED8, 'rw', 0))
    return _record(name, index, subs)


def _pdo_map(index, name, entries):
    subs = [_var('Number of mapped objects', index, 0, dt.UNSIGNED8, 'rw', len(entries))]
    for i in range(1, 9):
        value = 0
        if i <= len(entries):
            obj, bits = entries[i - 1]
            value = (obj << 16) | bits
        subs.append(_var(f'Mapped object {i}', index, i, dt.UNSIGNED32, 'rw', value))
    return _record(name, index, subs)


def make_od(node_id: int = 1, rated_torque_od: int = 177, rated_current_ma: int = 3170,
            max_torque_permille: int = 3000) -> ObjectDictionary:
    """The object dictionary of one drive with node id ``node_id``.

    ``rated_torque_od`` is the value of 0x6076 (in the drive's unit, see
    :class:`ulel_sim.hardware.units.DriveUnits.rated_torque_od`); the default PDO mapping
    is the drive's factory one (TPDO1 statusword, RPDO1 controlword), which the bridge
    replaces by :data:`PDO_LAYOUT`.
    """
    if not 1 <= int(node_id) <= 127:
        raise ValueError(f'node_id: must be in 1..127, got {node_id!r}')
    od = ObjectDictionary()
    od.node_id = node_id
    od.device_information.vendor_name = 'ulel (virtual EPOS-like drive)'
    od.device_information.vendor_number = VENDOR_ID
    od.device_information.product_name = 'ULEL virtual CiA 402 drive'
    od.device_information.product_number = PRODUCT_CODE
    od.device_information.nr_of_RXPDO = N_PDO
    od.device_information.nr_of_TXPDO = N_PDO
    od.device_information.allowed_baudrates = {125e3, 250e3, 500e3, 1000e3}
    add = od.add_object

    add(_var('Device type', DEVICE_TYPE, 0, dt.UNSIGNED32, 'ro', DEVICE_TYPE_402))
    add(_var('Error register', ERROR_REGISTER, 0, dt.UNSIGNED8, 'ro', 0, mappable=True))
    add(_var('COB-ID SYNC', COB_ID_SYNC, 0, dt.UNSIGNED32, 'rw', 0x80))
    add(_var('Communication cycle period', COMM_CYCLE_PERIOD, 0, dt.UNSIGNED32, 'rw', 0,
             unit='us'))
    add(_var('COB-ID EMCY', COB_ID_EMCY, 0, dt.UNSIGNED32, 'rw', 0x80 + node_id,
             default_raw='$NODEID+0x80'))
    hb = ODArray('Consumer heartbeat time', CONSUMER_HEARTBEAT)
    hb.add_member(_var('Number of entries', CONSUMER_HEARTBEAT, 0, dt.UNSIGNED8, 'const', 1))
    hb.add_member(_var('Consumer heartbeat time 1', CONSUMER_HEARTBEAT, 1, dt.UNSIGNED32,
                       'rw', 0, description='bits 16-23 node id, 0-15 time (ms)'))
    add(hb)
    add(_var('Producer heartbeat time', PRODUCER_HEARTBEAT, 0, dt.UNSIGNED16, 'rw', 0,
             unit='ms'))
    add(_record('Identity object', IDENTITY, [
        _var('Number of entries', IDENTITY, 0, dt.UNSIGNED8, 'const', 4),
        _var('Vendor-ID', IDENTITY, 1, dt.UNSIGNED32, 'ro', VENDOR_ID),
        _var('Product code', IDENTITY, 2, dt.UNSIGNED32, 'ro', PRODUCT_CODE),
        _var('Revision number', IDENTITY, 3, dt.UNSIGNED32, 'ro', 0x00010000),
        _var('Serial number', IDENTITY, 4, dt.UNSIGNED32, 'ro', node_id),
    ]))
    for n in range(N_PDO):
        add(_pdo_comm(RPDO_COMM + n, f'RPDO {n + 1} communication parameter',
                      0x200 + 0x100 * n, node_id, tpdo=False, enabled=n == 0))
        add(_pdo_map(RPDO_MAP + n, f'RPDO {n + 1} mapping parameter',
                     [(CONTROLWORD, 16)] if n == 0 else []))
    for n in range(N_PDO):
        add(_pdo_comm(TPDO_COMM + n, f'TPDO {n + 1} communication parameter',
                      0x180 + 0x100 * n, node_id, tpdo=True, enabled=n == 0))
        add(_pdo_map(TPDO_MAP + n, f'TPDO {n + 1} mapping parameter',
                     [(STATUSWORD, 16)] if n == 0 else []))

    add(_var('Current mode setting value', CURRENT_SETPOINT, 0, dt.INTEGER16, 'rw', 0,
             mappable=True, unit='mA'))
    add(_var('Error code', ERROR_CODE, 0, dt.UNSIGNED16, 'ro', 0, mappable=True))
    add(_var('Controlword', CONTROLWORD, 0, dt.UNSIGNED16, 'rw', 0, mappable=True))
    add(_var('Statusword', STATUSWORD, 0, dt.UNSIGNED16, 'ro', 0, mappable=True))
    add(_var('Quick stop option code', QUICK_STOP_OPTION, 0, dt.INTEGER16, 'rw', 2))
    add(_var('Modes of operation', MODES_OF_OPERATION, 0, dt.INTEGER8, 'rw', MODE_NONE,
             mappable=True))
    add(_var('Modes of operation display', MODES_DISPLAY, 0, dt.INTEGER8, 'ro', MODE_NONE,
             mappable=True))
    add(_var('Position actual value', POSITION_ACTUAL, 0, dt.INTEGER32, 'ro', 0,
             mappable=True, unit='counts'))
    add(_var('Velocity actual value', VELOCITY_ACTUAL, 0, dt.INTEGER32, 'ro', 0,
             mappable=True, unit='velocity unit'))
    add(_var('Target torque', TARGET_TORQUE, 0, dt.INTEGER16, 'rw', 0, mappable=True,
             unit='per mille of rated torque'))
    add(_var('Max torque', MAX_TORQUE, 0, dt.UNSIGNED16, 'rw', max_torque_permille,
             unit='per mille of rated torque'))
    add(_var('Motor rated current', RATED_CURRENT, 0, dt.UNSIGNED32, 'rw', rated_current_ma,
             unit='mA'))
    add(_var('Motor rated torque', RATED_TORQUE, 0, dt.UNSIGNED32, 'rw', rated_torque_od,
             unit='mN m (CiA 402; see DriveUnits.rated_torque_unit)'))
    add(_var('Torque actual value', TORQUE_ACTUAL, 0, dt.INTEGER16, 'ro', 0, mappable=True,
             unit='per mille of rated torque'))
    add(_var('Current actual value', CURRENT_ACTUAL, 0, dt.INTEGER16, 'ro', 0,
             mappable=True, unit='mA'))
    add(_var('Home offset', HOME_OFFSET, 0, dt.INTEGER32, 'rw', 0, unit='counts'))
    add(_var('Homing method', HOMING_METHOD, 0, dt.INTEGER8, 'rw', 37))
    add(_record('Homing speeds', HOMING_SPEEDS, [
        _var('Number of entries', HOMING_SPEEDS, 0, dt.UNSIGNED8, 'const', 2),
        _var('Speed for switch search', HOMING_SPEEDS, 1, dt.UNSIGNED32, 'rw', 100,
             unit='velocity unit'),
        _var('Speed for zero search', HOMING_SPEEDS, 2, dt.UNSIGNED32, 'rw', 10,
             unit='velocity unit'),
    ]))
    add(_var('Current threshold for homing', HOMING_CURRENT_THRESHOLD, 0, dt.UNSIGNED16,
             'rw', 500, unit='mA'))
    # bit 5 homing, bit 9 cst; EPOS current mode is vendor specific (bit 16+)
    add(_var('Supported drive modes', SUPPORTED_MODES, 0, dt.UNSIGNED32, 'ro',
             (1 << 5) | (1 << 9) | (1 << 16)))
    return od


def write_eds(path, node_id: int = 1, **kwargs) -> None:
    """Export :func:`make_od` as an EDS file (COB-IDs written as ``$NODEID+...``)."""
    from canopen.objectdictionary import export_od
    export_od(make_od(node_id, **kwargs), str(path), doc_type='eds')
