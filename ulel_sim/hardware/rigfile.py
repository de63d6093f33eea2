"""The rig file: one real (or virtual) ULEL's drives, scaling, limits and homing, checked.

A rig file (``config/rig_<name>.yaml``) says everything the bridge needs to know about the
hardware it drives, per joint (in the joint order of the graph: shoulder, elbow)::

    rig:
      name: virtual
      bus: {interface: loopback, channel: ulel-rig, bitrate: 1000000}
      joints:
        shoulder:
          node_id: 1                     # CANopen node id, 1..127
          identity: {vendor_id: 0xFB, product_code: 0x402}     # 0x1018:1 / :2
          gear_ratio: 160.0              # motor turns per joint turn
          gear_efficiency: 0.75
          torque_constant: 0.0603        # N m / A
          rated_torque: 0.177            # N m (motor), 0x6076 in rated_torque_unit
          rated_torque_unit: 0.001       # N m per LSB of 0x6076
          current_limit: 10.0            # A
          encoder_counts_per_rev: 4096   # counts per motor turn (quadrature)
          direction: 1                   # +1 / -1
          position_offset: 9216          # counts at q = 0 after homing (ulel-rig home)
          velocity_unit: rpm
          velocity_scale: 1.0
          torque_limit: 40.0             # N m at the joint, the bridge's last line
          position_limits: [-0.2, 2.2]   # rad: outside -> safe state; activate refused
          homing:
            method: -2                   # 0x6098 (see HOMING_METHODS)
            speed_search: 0.2            # rad/s at the joint, towards the hard stop
            speed_zero: 0.02             # rad/s, back off the stop to the index pulse
            current_threshold: 3.0       # A: hard stop detected (hard-stop methods)
            home_offset: 0               # counts the drive gives the reference (0x607C)
            reference_angle: -0.25       # rad: the joint angle of the reference
            timeout: 60.0                # s
      virtual:                           # only the virtual drives read it (the simulated rig)
        shoulder: {hard_stop: -0.27, wake_counts: 123457}

Checks (:func:`load_rig`, :func:`parse_rig`): every field present, of its type, in its
range and unit; the torque limit within what the drive can give (``current_limit`` x
``torque_constant`` x gear) and fitting the INT16 target; the position limits ordered; the
reference inside the range the hard stop leaves; ``position_offset`` consistent with the
homing (``home_offset - direction * reference_angle / rad_per_count``, to one count: else
the joint angle after homing would be wrong, so ``ulel-rig home`` rewrites it). Any failure
is a :class:`RigFileError` whose message is one line naming the file and the field.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml

from .units import INT16, DriveUnits, JointConfig

#: homing methods (0x6098) the bridge and the virtual drives implement: value -> (search
#: direction, uses the index pulse, what it references); negative values are Maxon's
#: hard-stop ("current threshold") methods, 37 is CiA 402's "home on current position"
HOMING_METHODS = {
    -1: (+1, True, 'hard stop in the positive direction, then the index pulse'),
    -2: (-1, True, 'hard stop in the negative direction, then the index pulse'),
    -3: (+1, False, 'hard stop in the positive direction'),
    -4: (-1, False, 'hard stop in the negative direction'),
    37: (0, False, 'the current position'),
}
JOINT_NAMES = ('shoulder', 'elbow')
_UNIT_KEYS = ('encoder_counts_per_rev', 'gear_ratio', 'gear_efficiency', 'torque_constant',
              'rated_torque', 'rated_torque_unit', 'current_limit', 'direction',
              'position_offset', 'velocity_unit', 'velocity_scale')
_FLOAT_KEYS = ('gear_ratio', 'gear_efficiency', 'torque_constant', 'rated_torque',
               'rated_torque_unit', 'current_limit', 'velocity_scale')
_HOMING_KEYS = ('method', 'speed_search', 'speed_zero', 'current_threshold', 'home_offset',
                'reference_angle', 'timeout')
_JOINT_KEYS = ('node_id', 'identity', *_UNIT_KEYS, 'torque_limit', 'position_limits', 'homing')
_VIRTUAL_KEYS = ('hard_stop', 'wake_counts', 'reference_angle', 'homed')


class RigFileError(ValueError):
    """A rig file that cannot be used; the message is one line naming file and field."""


@dataclass(frozen=True)
class Homing:
    """One joint's homing (0x6098 method and its parameters; speeds in rad/s at the joint)."""

    method: int
    speed_search: float
    speed_zero: float
    current_threshold: float        # A
    home_offset: int                # counts (0x607C)
    reference_angle: float          # rad
    timeout: float                  # s

    @property
    def direction(self) -> int:
        return HOMING_METHODS[self.method][0]

    @property
    def uses_index(self) -> bool:
        return HOMING_METHODS[self.method][1]


@dataclass(frozen=True)
class VirtualJoint:
    """What the virtual drive of a joint simulates (the rig's truth, for the tests)."""

    hard_stop: float                # rad, the mechanical stop the search runs into
    reference_angle: float          # rad, where the reference really is
    wake_counts: int                # counts the encoder shows at q = 0 before homing
    homed: bool                     # the drive starts homed (kept its reference)


@dataclass(frozen=True)
class RigJoint:
    name: str
    node_id: int
    vendor_id: int
    product_code: int
    units: DriveUnits
    torque_limit: float             # N m
    position_limits: tuple          # (lo, hi) rad
    homing: Homing
    virtual: VirtualJoint

    @property
    def joint_config(self) -> JointConfig:
        return JointConfig(self.name, self.node_id, self.units)

    def expected_offset(self) -> int:
        """``position_offset`` the homing implies (counts at q = 0 in the homed frame)."""
        u, h = self.units, self.homing
        return int(h.home_offset - u.direction * round(h.reference_angle / u.rad_per_count))


@dataclass(frozen=True)
class Rig:
    name: str
    path: Path | None
    interface: str
    channel: str
    bitrate: int
    joints: tuple = field(default_factory=tuple)

    @property
    def joint_configs(self) -> tuple:
        return tuple(j.joint_config for j in self.joints)

    @property
    def torque_limit(self) -> tuple:
        return tuple(j.torque_limit for j in self.joints)

    @property
    def position_limits(self) -> tuple:
        return (tuple(j.position_limits[0] for j in self.joints),
                tuple(j.position_limits[1] for j in self.joints))

    def joint(self, name: str) -> RigJoint:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(name)


def _num(where, v, lo=None, hi=None, integer=False, unit=''):
    ok = isinstance(v, int) if integer else isinstance(v, (int, float))
    if isinstance(v, bool) or not ok or (not integer and not math.isfinite(v)):
        raise RigFileError(f'{where}: must be {"an integer" if integer else "a finite number"}'
                           f'{f" ({unit})" if unit else ""}, got {v!r}')
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise RigFileError(f'{where}: must be in [{lo}, {hi}]{f" {unit}" if unit else ""}, '
                           f'got {v!r}')
    return v


def _mapping(where, v, keys, required=None):
    if not isinstance(v, dict):
        raise RigFileError(f'{where}: must be a mapping, got {v!r}')
    for k in v:
        if k not in keys:
            raise RigFileError(f'{where}.{k}: unknown field (known: {", ".join(keys)})')
    for k in (keys if required is None else required):
        if k not in v:
            raise RigFileError(f'{where}.{k}: missing')
    return v


def _joint(where, name, jv, virt, check_offset=True) -> RigJoint:
    _mapping(where, jv, _JOINT_KEYS)
    node_id = _num(f'{where}.node_id', jv['node_id'], 1, 127, integer=True)
    ident = _mapping(f'{where}.identity', jv['identity'], ('vendor_id', 'product_code'))
    vendor = _num(f'{where}.identity.vendor_id', ident['vendor_id'], 0, 0xFFFFFFFF, True)
    product = _num(f'{where}.identity.product_code', ident['product_code'], 0, 0xFFFFFFFF,
                   True)
    uv = {k: jv[k] for k in _UNIT_KEYS}
    for k in _FLOAT_KEYS:
        _num(f'{where}.{k}', uv[k])
        uv[k] = float(uv[k])
    try:
        units = DriveUnits(**uv, where=where)
    except (ValueError, TypeError) as exc:
        raise RigFileError(str(exc)) from None
    tl = float(_num(f'{where}.torque_limit', jv['torque_limit'], 0.0, None, unit='N m'))
    if tl <= 0:
        raise RigFileError(f'{where}.torque_limit: must be > 0 N m, got {tl!r}')
    if tl > units.max_joint_torque * (1 + 1e-9):
        raise RigFileError(
            f'{where}.torque_limit: {tl} N m exceeds what the drive gives at its current '
            f'limit ({units.max_joint_torque:.3f} N m = current_limit x torque_constant x '
            f'gear_ratio x gear_efficiency)')
    if abs(units.torque_to_permille(tl)) >= INT16[1]:
        raise RigFileError(f'{where}.torque_limit: {tl} N m does not fit the INT16 '
                           f'per-mille target')
    pl = jv['position_limits']
    if not isinstance(pl, list) or len(pl) != 2:
        raise RigFileError(f'{where}.position_limits: must be [low, high] (rad), got {pl!r}')
    lo = float(_num(f'{where}.position_limits[0]', pl[0], -2 * math.pi, 2 * math.pi, unit='rad'))
    hi = float(_num(f'{where}.position_limits[1]', pl[1], -2 * math.pi, 2 * math.pi, unit='rad'))
    if hi <= lo:
        raise RigFileError(f'{where}.position_limits: high {hi} must exceed low {lo} (rad)')
    hw = f'{where}.homing'
    hv = _mapping(hw, jv['homing'], _HOMING_KEYS)
    method = hv['method']
    if isinstance(method, bool) or method not in HOMING_METHODS:
        raise RigFileError(f'{hw}.method: must be one of {sorted(HOMING_METHODS)} (0x6098), '
                           f'got {method!r}')
    ss = float(_num(f'{hw}.speed_search', hv['speed_search'], 1e-4, 2.0, unit='rad/s'))
    sz = float(_num(f'{hw}.speed_zero', hv['speed_zero'], 1e-5, 2.0, unit='rad/s'))
    if sz > ss:
        raise RigFileError(f'{hw}.speed_zero: {sz} rad/s must not exceed speed_search {ss}')
    ct = float(_num(f'{hw}.current_threshold', hv['current_threshold'], 0.0, None, unit='A'))
    if not 0 < ct <= units.current_limit:
        raise RigFileError(f'{hw}.current_threshold: must be in (0, current_limit = '
                           f'{units.current_limit}] A, got {ct}')
    ho = _num(f'{hw}.home_offset', hv['home_offset'], -(2 ** 31), 2 ** 31 - 1, True)
    ra = float(_num(f'{hw}.reference_angle', hv['reference_angle'], -2 * math.pi,
                    2 * math.pi, unit='rad'))
    to = float(_num(f'{hw}.timeout', hv['timeout'], 0.1, 3600.0, unit='s'))
    homing = Homing(method, ss, sz, ct, ho, ra, to)
    # the reference must lie off the limits' side the search runs to (else the joint would
    # be driven outside its range to find it)
    d = homing.direction
    if d < 0 and ra > lo or d > 0 and ra < hi:
        raise RigFileError(
            f'{hw}.reference_angle: {ra} rad must lie beyond the position limit the search '
            f'runs to ({"low" if d < 0 else "high"} {lo if d < 0 else hi} rad)')
    vv = _mapping(f'rig.virtual.{name}', virt if virt is not None else {}, _VIRTUAL_KEYS, ())
    turn = 2 * math.pi / units.gear_ratio             # one motor turn at the joint, rad
    vra = float(_num(f'rig.virtual.{name}.reference_angle', vv.get('reference_angle', ra),
                     -2 * math.pi, 2 * math.pi, unit='rad'))
    stop = float(_num(f'rig.virtual.{name}.hard_stop',
                      vv.get('hard_stop', vra + 0.5 * turn * d),
                      -2 * math.pi, 2 * math.pi, unit='rad'))
    wake = _num(f'rig.virtual.{name}.wake_counts', vv.get('wake_counts', 0), -(2 ** 30),
                2 ** 30, True)
    homed = vv.get('homed', False)
    if not isinstance(homed, bool):
        raise RigFileError(f'rig.virtual.{name}.homed: must be true or false, got {homed!r}')
    joint = RigJoint(name, node_id, vendor, product, units, tl, (lo, hi), homing,
                     VirtualJoint(stop, vra, wake, homed))
    exp = joint.expected_offset()
    if check_offset and abs(units.position_offset - exp) > 1:
        raise RigFileError(
            f'{where}.position_offset: {units.position_offset} counts disagrees with the '
            f'homing (home_offset - direction x reference_angle / rad_per_count = {exp}): '
            f'run ulel-rig home, or fix homing.reference_angle')
    return joint


def parse_rig(data, path: Path | None = None, check_offset: bool = True) -> Rig:
    """A :class:`Rig` from the parsed YAML ``data``; :class:`RigFileError` naming the field
    (prefixed with the file when ``path`` is given)."""
    try:
        return _parse(data, path, check_offset)
    except RigFileError as exc:
        raise RigFileError(f'{path}: {exc}' if path is not None else str(exc)) from None


def _parse(data, path, check_offset):
    top = _mapping('file', data, ('rig',))
    r = _mapping('rig', top['rig'], ('name', 'bus', 'joints', 'virtual'), ('name', 'bus',
                                                                             'joints'))
    name = r['name']
    if not isinstance(name, str) or not name:
        raise RigFileError(f'rig.name: must be a non-empty string, got {name!r}')
    bus = _mapping('rig.bus', r['bus'], ('interface', 'channel', 'bitrate'))
    for k in ('interface', 'channel'):
        if not isinstance(bus[k], str) or not bus[k]:
            raise RigFileError(f'rig.bus.{k}: must be a non-empty string, got {bus[k]!r}')
    bitrate = _num('rig.bus.bitrate', bus['bitrate'], 10_000, 1_000_000, True, 'bit/s')
    joints = _mapping('rig.joints', r['joints'], JOINT_NAMES)
    virt = _mapping('rig.virtual', r.get('virtual') or {}, JOINT_NAMES, ())
    out = tuple(_joint(f'rig.joints.{n}', n, joints[n], virt.get(n), check_offset)
                for n in JOINT_NAMES)
    ids = [j.node_id for j in out]
    if len(set(ids)) != len(ids):
        raise RigFileError(f'rig.joints.elbow.node_id: {ids[1]} is also the shoulder\'s: '
                           f'node ids must differ')
    return Rig(name, path, bus['interface'], bus['channel'], bitrate, out)


def load_rig(path, check_offset: bool = True) -> Rig:
    """Read and check the rig file at ``path`` (:class:`RigFileError`, one line);
    ``check_offset`` false: ``position_offset`` may disagree (``ulel-rig home`` fixes it)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise RigFileError(f'{path}: cannot read the rig file ({exc.strerror})') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark is not None else ''
        raise RigFileError(f'{path}: not YAML{where}') from None
    return parse_rig(data, path, check_offset)


def write_offsets(path, offsets: dict) -> Path:
    """Set ``rig.joints.<joint>.position_offset`` to ``offsets[joint]`` in the file at
    ``path``, keeping the old file as ``<path>.bak`` (comments and layout of every other
    line kept: the line of each ``position_offset`` is rewritten in place). Returns the
    backup's path. The new file is checked before it replaces the old one."""
    path = Path(path)
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    joint, done = None, set()
    for i, line in enumerate(lines):
        s = line.strip()
        for n in JOINT_NAMES:
            if s.startswith(f'{n}:') and line.startswith('    ') and not line.startswith(
                    '      '):
                joint = n
        if s.startswith('position_offset:') and joint in offsets and joint not in done:
            indent = line[:len(line) - len(line.lstrip())]
            comment = line.split('#', 1)[1].rstrip('\n') if '#' in line else ''
            lines[i] = (f'{indent}position_offset: {int(offsets[joint])}'
                        + (f'   #{comment}' if comment else '') + '\n')
            done.add(joint)
    missing = set(offsets) - done
    if missing:
        raise RigFileError(f'{path}: no position_offset line for {", ".join(sorted(missing))}')
    new = ''.join(lines)
    parse_rig(yaml.safe_load(new), path)          # never write a file that does not load
    bak = path.with_name(path.name + '.bak')
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(new)
    os.replace(path, bak)
    os.replace(tmp, path)
    return bak


def with_joint(rig: Rig, name: str, **changes) -> Rig:
    """``rig`` with joint ``name``'s fields replaced (tests, fault injection)."""
    return replace(rig, joints=tuple(replace(j, **changes) if j.name == name else j
                                     for j in rig.joints))
