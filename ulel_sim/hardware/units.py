"""Drive units <-> joint SI units, per joint, from a validated config (no I/O).

One joint = one motor with an incremental encoder on its shaft and a gearhead of ratio
``gear_ratio`` (motor turns per joint turn) and efficiency ``gear_efficiency``::

    motor torque  tau_m = direction * tau_joint / (gear_ratio * gear_efficiency)
    joint torque  tau_j = direction * tau_m * gear_ratio * gear_efficiency
    current       I     = tau_m / torque_constant
    position      q     = direction * (counts - position_offset) * 2 pi / (cpr * gear_ratio)
    velocity      q'    = direction * v * velocity_scale * 2 pi / 60 / gear_ratio        (rpm)
                  q'    = direction * v * velocity_scale * 2 pi / (cpr * gear_ratio)   (counts/s)

Drive-side values (CiA 402 / EPOS):

* target / actual torque (0x6071 / 0x6077): INT16, per mille (1/1000) of the motor rated
  torque 0x6076; the OD stores 0x6076 as an integer in ``rated_torque_unit`` N m
  (CiA 402: mN m = 1e-3; EPOS4 firmware uses uN m: set 1e-6);
* current mode (EPOS "current mode setting value" 0x2030, actual 0x6078): INT16, mA;
* position actual 0x6064: INT32 encoder counts (``cpr`` = counts per motor turn after
  quadrature, e.g. 4 x 1024 lines);
* velocity actual 0x606C: INT32 in rpm of the motor shaft (EPOS default) or counts/s, one
  LSB being ``velocity_scale`` of that unit (0.001 for an EPOS4 set to milli-rpm).

Integers are rounded half away from zero and saturated to their field; a non-finite input
raises (the bridge replaces non-finite torques by zero before converting). The efficiency
is one constant for both power-flow directions (a backdriven gear is less efficient: the
joint torque actually produced is then overestimated, the safe side for a torque limit).

The defaults are OUR CHOICE (the paper only says "Maxon DC motors"): a Maxon RE 40 48 V
(kt 60.3 mN m/A, nominal torque 177 mN m) on a 160:1 gearhead at the shoulder and an RE 30
48 V (kt 53.8 mN m/A, 88.3 mN m) on 100:1 at the elbow, both 75 % efficient, with 1024-line
encoders. Their per-mille steps are 21 mN m (shoulder) and 6.6 mN m (elbow) at the joint.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from functools import cached_property

TWO_PI = 2.0 * math.pi
INT16 = (-32768, 32767)
INT32 = (-2147483648, 2147483647)
VELOCITY_UNITS = ('rpm', 'counts_per_s')


def round_half_away(x: float) -> int:
    """Nearest integer, halves away from zero (symmetric for +/- torques)."""
    if not math.isfinite(x):
        raise ValueError(f'cannot convert non-finite value {x!r} to a drive integer')
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def saturate(n: int, lo_hi: tuple[int, int]) -> int:
    """Clip integer ``n`` to the inclusive range ``lo_hi``."""
    return lo_hi[0] if n < lo_hi[0] else (lo_hi[1] if n > lo_hi[1] else n)


@dataclass(frozen=True)
class DriveUnits:
    """Scaling of one joint's drive. Validation errors name ``<where>.<key>``."""

    encoder_counts_per_rev: int = 4096     # counts per motor revolution (quadrature)
    gear_ratio: float = 160.0              # motor revolutions per joint revolution
    gear_efficiency: float = 0.75          # (0, 1]
    torque_constant: float = 0.0603        # N m / A
    rated_torque: float = 0.177            # N m at the motor shaft (0x6076)
    rated_torque_unit: float = 1e-3        # N m per LSB of 0x6076 (CiA 402: mN m)
    current_limit: float = 10.0            # A, drive output current limit
    direction: int = 1                     # +1, or -1 if the motor turns against the joint
    position_offset: int = 0               # counts at q = 0 (homing)
    velocity_unit: str = 'rpm'             # unit of 0x606C: 'rpm' or 'counts_per_s'
    velocity_scale: float = 1.0            # value of one LSB of 0x606C in velocity_unit
    where: str = field(default='units', compare=False, repr=False)   # key prefix in errors

    def __post_init__(self):
        w = self.where

        def bad(key, msg, v):
            raise ValueError(f'{w}.{key}: {msg}, got {v!r}')

        def positive(key):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) \
                    or not math.isfinite(v) or v <= 0:
                bad(key, 'must be a positive finite number', v)

        v = self.encoder_counts_per_rev
        if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
            bad('encoder_counts_per_rev', 'must be a positive integer', v)
        for key in ('gear_ratio', 'gear_efficiency', 'torque_constant', 'rated_torque',
                    'rated_torque_unit', 'current_limit', 'velocity_scale'):
            positive(key)
        if self.gear_efficiency > 1.0:
            bad('gear_efficiency', 'must be in (0, 1]', self.gear_efficiency)
        if self.direction not in (1, -1) or isinstance(self.direction, bool):
            bad('direction', 'must be 1 or -1', self.direction)
        v = self.position_offset
        if isinstance(v, bool) or not isinstance(v, int) or not INT32[0] <= v <= INT32[1]:
            bad('position_offset', 'must be an INT32 count', v)
        if self.velocity_unit not in VELOCITY_UNITS:
            bad('velocity_unit', f'must be one of {VELOCITY_UNITS}', self.velocity_unit)
        od = self.rated_torque / self.rated_torque_unit
        if not 1 <= od <= 0xFFFFFFFF:
            bad('rated_torque', f'is {od:.3g} LSB of rated_torque_unit '
                f'{self.rated_torque_unit} N m: must fit UNSIGNED32 and be >= 1', self.rated_torque)

    # ---------------------------------------------------------------- construction

    @classmethod
    def from_mapping(cls, values: dict, where: str = 'units') -> 'DriveUnits':
        """Build from a config mapping; unknown keys are refused with their name."""
        known = {f.name for f in fields(cls)} - {'where'}
        for k in values:
            if k not in known:
                raise ValueError(f'{where}.{k}: unknown drive unit key '
                                 f'(known: {", ".join(sorted(known))})')
        vals = dict(values)
        for k in ('gear_ratio', 'gear_efficiency', 'torque_constant', 'rated_torque',
                  'rated_torque_unit', 'current_limit', 'velocity_scale'):
            if k in vals and isinstance(vals[k], int) and not isinstance(vals[k], bool):
                vals[k] = float(vals[k])
        return cls(**vals, where=where)

    # ---------------------------------------------------------------- derived figures
    # (cached: the cycle converts with them several times a SYNC; the fields are frozen)

    @cached_property
    def joint_per_motor_torque(self) -> float:
        """Joint torque per motor torque, ``gear_ratio * gear_efficiency``."""
        return self.gear_ratio * self.gear_efficiency

    @cached_property
    def rated_torque_od(self) -> int:
        """Integer value of 0x6076 for :attr:`rated_torque`."""
        return round_half_away(self.rated_torque / self.rated_torque_unit)

    @cached_property
    def rated_torque_exact(self) -> float:
        """Rated torque (N m) as the drive knows it (0x6076 is an integer)."""
        return self.rated_torque_od * self.rated_torque_unit

    @cached_property
    def torque_per_permille(self) -> float:
        """Joint torque of one per-mille step (N m)."""
        return self.rated_torque_exact / 1000.0 * self.joint_per_motor_torque

    @cached_property
    def torque_per_ma(self) -> float:
        """Joint torque of one mA (N m)."""
        return self.torque_constant / 1000.0 * self.joint_per_motor_torque

    @cached_property
    def max_joint_torque(self) -> float:
        """Joint torque at the current limit (N m)."""
        return self.current_limit * self.torque_constant * self.joint_per_motor_torque

    @cached_property
    def rad_per_count(self) -> float:
        """Joint angle of one encoder count (rad)."""
        return TWO_PI / (self.encoder_counts_per_rev * self.gear_ratio)

    @cached_property
    def rad_s_per_velocity_lsb(self) -> float:
        """Joint speed of one LSB of 0x606C (rad/s)."""
        if self.velocity_unit == 'rpm':
            return self.velocity_scale * TWO_PI / 60.0 / self.gear_ratio
        return self.velocity_scale * self.rad_per_count

    # ---------------------------------------------------------------- torque

    def torque_to_permille(self, tau: float) -> int:
        """Joint torque (N m) -> target torque 0x6071 (INT16 per mille of rated torque)."""
        return saturate(round_half_away(self.direction * tau / self.torque_per_permille), INT16)

    def permille_to_torque(self, value: int) -> float:
        """Torque actual/target (per mille) -> joint torque (N m)."""
        return self.direction * int(value) * self.torque_per_permille

    def torque_to_current_ma(self, tau: float) -> int:
        """Joint torque (N m) -> motor current set value (INT16 mA)."""
        return saturate(round_half_away(self.direction * tau / self.torque_per_ma), INT16)

    def current_ma_to_torque(self, value: int) -> float:
        """Motor current (mA) -> joint torque (N m)."""
        return self.direction * int(value) * self.torque_per_ma

    def motor_torque(self, tau_joint: float) -> float:
        """Joint torque -> torque at the motor shaft (N m), signed as the motor turns."""
        return self.direction * tau_joint / self.joint_per_motor_torque

    # ---------------------------------------------------------------- position, velocity

    def counts_to_rad(self, counts: int) -> float:
        """Position actual 0x6064 (counts) -> joint angle (rad)."""
        return self.direction * (int(counts) - self.position_offset) * self.rad_per_count

    def rad_to_counts(self, q: float) -> int:
        """Joint angle (rad) -> encoder counts (INT32)."""
        return saturate(self.position_offset
                        + round_half_away(self.direction * q / self.rad_per_count), INT32)

    def velocity_to_rad_s(self, value: int) -> float:
        """Velocity actual 0x606C -> joint speed (rad/s)."""
        return self.direction * int(value) * self.rad_s_per_velocity_lsb

    def rad_s_to_velocity(self, qd: float) -> int:
        """Joint speed (rad/s) -> 0x606C units (INT32)."""
        return saturate(round_half_away(self.direction * qd / self.rad_s_per_velocity_lsb),
                        INT32)


#: Defaults of the two ULEL joints (OUR CHOICE, see the module docstring).
DEFAULT_UNITS = {
    'shoulder': DriveUnits(where='shoulder'),
    'elbow': DriveUnits(gear_ratio=100.0, torque_constant=0.0538, rated_torque=0.0883,
                        current_limit=5.0, where='elbow'),
}


@dataclass(frozen=True)
class JointConfig:
    """One joint's drive on the bus: its name, CANopen node id and scaling."""

    name: str
    node_id: int
    units: DriveUnits = field(default_factory=DriveUnits)

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f'joints.name: must be a non-empty string, got {self.name!r}')
        v = self.node_id
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 127:
            raise ValueError(f'{self.name}.node_id: must be an integer in 1..127, got {v!r}')
        if not isinstance(self.units, DriveUnits):
            raise ValueError(f'{self.name}.units: must be a DriveUnits, got {self.units!r}')

    @classmethod
    def from_mapping(cls, name: str, values: dict, where: str | None = None) -> 'JointConfig':
        """``{'node_id': 1, <DriveUnits keys>...}`` -> JointConfig; errors name the key."""
        where = where or name
        vals = dict(values)
        if 'node_id' not in vals:
            raise ValueError(f'{where}.node_id: missing')
        node_id = vals.pop('node_id')
        if isinstance(node_id, bool) or not isinstance(node_id, int) \
                or not 1 <= node_id <= 127:
            raise ValueError(f'{where}.node_id: must be an integer in 1..127, got {node_id!r}')
        return cls(name, node_id, DriveUnits.from_mapping(vals, where=where))


#: The two ULEL joints on node ids 1 (shoulder) and 2 (elbow), with :data:`DEFAULT_UNITS`.
DEFAULT_JOINTS = (JointConfig('shoulder', 1, DEFAULT_UNITS['shoulder']),
                  JointConfig('elbow', 2, DEFAULT_UNITS['elbow']))
