"""The bridge's configuration (no I/O; see :mod:`ulel_sim.hardware.bridge`)."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from . import od as OD
from .units import DEFAULT_JOINTS, JointConfig

SAFE_ACTIONS = ('quick_stop', 'disable_voltage')
TORQUE_MODES = tuple(OD.TORQUE_MODES)


@dataclass(frozen=True)
class BridgeConfig:
    """Everything the bridge needs; validation errors name ``bridge.<key>``.

    Bus: ``interface``/``channel``/``bitrate`` as python-can takes them (``virtual`` +
    a unique channel name for the simulated drives, ``socketcan`` + ``can0`` on a robot).
    """

    joints: tuple = DEFAULT_JOINTS
    interface: str = 'virtual'
    channel: str = 'ulel-can0'
    bitrate: int = 1_000_000
    period: float = 0.004                     # s, SYNC period (250 Hz)
    torque_limit: tuple = (40.0, 20.0)        # N m per joint, last line (as plant_sim)
    torque_mode: str = 'cst'                  # 'cst' (0x6071 per mille) or 'current' (mA)
    safe_action: str = 'quick_stop'           # controlword of the safe state
    immediate_stop: bool = True               # e-stop/fault: that controlword by SDO at once
    response_timeout: float = 0.003           # s after SYNC for every TPDO (real time: < period)
    max_missed_responses: int = 3             # consecutive missing answers -> safe (12 ms)
    overrun_periods: float = 20.0             # a cycle later than this (80 ms): loss, latched
    gap_periods: float = 1.5                  # later than this: a gap, ridden through (.gaps)
    burst_late_periods: float = 25.0          # stale time in the window beyond this: limp
    burst_window: int = 250                   # cycles of that window
    recover_cycles: int = 25                  # on-time cycles that end a limp
    grace_cycles: int = 25                    # first cycles after start: no lateness check
    heartbeat_period_ms: int = 10             # producer time written to each drive (0x1017)
    heartbeat_timeout: float = 0.1            # s without a drive heartbeat -> safe state (>
    #                                           overrun + heartbeat period; drives: 0x1016)
    master_node_id: int = 0x7F                # id of the bridge's own heartbeat (0x700+id)
    master_heartbeat_ms: int = 20             # bridge heartbeat period, from the tick
    drive_consumer_timeout_ms: int = 100      # drives fault without it (0x1016); 0 = off
    check_rated_torque: bool = True           # refuse a drive whose 0x6076 differs
    sdo_timeout: float = 0.5                  # s per SDO transfer during bring-up
    bringup_timeout: float = 2.0              # s for each drive to reach a state
    rearm_timeout_cycles: int = 250           # ticks for request_rearm to succeed
    joint_limits: tuple | None = None         # ((q_min...), (q_max...)) rad: outside -> safe
    eds_path: str | None = None               # vendor EDS for real drives; None = od.make_od

    def __post_init__(self):
        def bad(key, msg, v):
            raise ValueError(f'bridge.{key}: {msg}, got {v!r}')

        js = tuple(self.joints)
        object.__setattr__(self, 'joints', js)
        if not js or not all(isinstance(j, JointConfig) for j in js):
            bad('joints', 'must be a non-empty sequence of JointConfig', self.joints)
        names = [j.name for j in js]
        ids = [j.node_id for j in js]
        if len(set(names)) != len(names):
            bad('joints', 'joint names must differ', names)
        if len(set(ids)) != len(ids):
            bad('joints', 'node ids must differ', ids)
        if self.master_node_id in ids or not 1 <= self.master_node_id <= 127:
            bad('master_node_id', 'must be in 1..127 and differ from the drives',
                self.master_node_id)
        lim = tuple(float(x) for x in self.torque_limit)
        object.__setattr__(self, 'torque_limit', lim)
        if len(lim) != len(js) or not all(math.isfinite(x) and x > 0 for x in lim):
            bad('torque_limit', f'must be {len(js)} positive finite values', self.torque_limit)
        for key in ('period', 'response_timeout', 'heartbeat_timeout', 'sdo_timeout',
                    'bringup_timeout', 'overrun_periods'):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v <= 0:
                bad(key, 'must be a positive finite number', v)
        if self.overrun_periods < 1.0:
            bad('overrun_periods', 'must be >= 1', self.overrun_periods)
        if not 1.0 <= self.gap_periods < self.overrun_periods:
            bad('gap_periods', f'must be >= 1 and below overrun_periods '
                f'({self.overrun_periods})', self.gap_periods)
        for key in ('max_missed_responses', 'rearm_timeout_cycles', 'burst_window',
                    'recover_cycles'):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad(key, 'must be an integer >= 1', v)
        for key in ('heartbeat_period_ms', 'master_heartbeat_ms', 'drive_consumer_timeout_ms'):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 0xFFFF:
                bad(key, 'must be an integer in 0..65535 (ms)', v)
        if self.heartbeat_period_ms and self.heartbeat_timeout * 1e3 <= self.heartbeat_period_ms:
            bad('heartbeat_timeout', f'must exceed heartbeat_period_ms '
                f'({self.heartbeat_period_ms} ms)', self.heartbeat_timeout)
        if self.drive_consumer_timeout_ms and (
                not self.master_heartbeat_ms
                or self.drive_consumer_timeout_ms <= self.master_heartbeat_ms):
            bad('drive_consumer_timeout_ms', f'must exceed master_heartbeat_ms '
                f'({self.master_heartbeat_ms} ms), which must be > 0',
                self.drive_consumer_timeout_ms)
        if self.torque_mode not in TORQUE_MODES:
            bad('torque_mode', f'must be one of {TORQUE_MODES}', self.torque_mode)
        if self.safe_action not in SAFE_ACTIONS:
            bad('safe_action', f'must be one of {SAFE_ACTIONS}', self.safe_action)
        for j, tl in zip(js, lim):
            u = j.units
            raw = (u.torque_to_permille(tl) if self.torque_mode == 'cst'
                   else u.torque_to_current_ma(tl))
            if abs(raw) >= 32767:
                bad('torque_limit', f'{j.name}: {tl} N m does not fit the INT16 target '
                    f'({self.torque_mode})', self.torque_limit)
        if self.joint_limits is not None:
            lo, hi = (np.asarray(x, dtype=float) for x in self.joint_limits)
            if lo.shape != (len(js),) or hi.shape != (len(js),) or np.any(hi <= lo) \
                    or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                bad('joint_limits', 'must be (q_min, q_max), finite, q_max > q_min',
                    self.joint_limits)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @classmethod
    def from_mapping(cls, values: dict, where: str = 'bridge') -> 'BridgeConfig':
        """From a config mapping; ``joints`` maps joint name -> JointConfig keys."""
        known = {f.name for f in fields(cls)}
        vals = dict(values)
        for k in vals:
            if k not in known:
                raise ValueError(f'{where}.{k}: unknown bridge key '
                                 f'(known: {", ".join(sorted(known))})')
        if 'joints' in vals and isinstance(vals['joints'], dict):
            vals['joints'] = tuple(JointConfig.from_mapping(name, jv, f'{where}.joints.{name}')
                                   for name, jv in vals['joints'].items())
        for k in ('torque_limit', 'joint_limits'):
            if k in vals and isinstance(vals[k], list):
                vals[k] = tuple(tuple(x) if isinstance(x, list) else x for x in vals[k])
        return cls(**vals)

    def with_channel(self, channel: str) -> 'BridgeConfig':
        return replace(self, channel=channel)
