"""Drive scaling: torque (per mille, mA), position (counts), velocity (rpm, counts/s).

Hand-computed values on round numbers, round trips within half an LSB, saturation, sign
conventions, and config validation that names the offending key.
"""
import math

import numpy as np
import pytest

from ulel_sim.hardware.bridge import BridgeConfig
from ulel_sim.hardware.units import (DEFAULT_UNITS, DriveUnits, JointConfig,
                                     round_half_away)

TWO_PI = 2 * math.pi

# rated 0.1 N m, gear 100:1 at 50 %: one per mille = 0.1e-3 * 100 * 0.5 = 5 mN m at the joint
# kt 0.05 N m/A: one mA = 0.05e-3 * 50 = 2.5 mN m; encoder 1000 counts x 50 = 50000 / joint turn
ROUND = DriveUnits(encoder_counts_per_rev=1000, gear_ratio=50.0, gear_efficiency=0.5,
                   torque_constant=0.05, rated_torque=0.1, current_limit=4.0)
ROUND_TQ = DriveUnits(gear_ratio=100.0, gear_efficiency=0.5, rated_torque=0.1,
                      torque_constant=0.05)


def test_torque_hand_values():
    u = ROUND_TQ
    assert u.torque_per_permille == pytest.approx(0.005)
    assert u.torque_to_permille(1.0) == 200
    assert u.torque_to_permille(-1.2345) == -247          # -246.9
    assert u.torque_to_permille(0.0025) == 1              # half away from zero
    assert u.torque_to_permille(-0.0025) == -1
    assert u.torque_to_permille(0.0024) == 0
    assert u.permille_to_torque(200) == pytest.approx(1.0)
    assert u.permille_to_torque(-247) == pytest.approx(-1.235)
    assert u.torque_to_permille(1e6) == 32767             # INT16 saturation
    assert u.torque_to_permille(-1e6) == -32768
    assert u.motor_torque(1.0) == pytest.approx(0.02)     # 1 / (100 * 0.5)


def test_current_hand_values():
    u = ROUND_TQ
    assert u.torque_per_ma == pytest.approx(0.0025)
    assert u.torque_to_current_ma(1.0) == 400             # 0.02 N m / 0.05 N m/A = 0.4 A
    assert u.current_ma_to_torque(-400) == pytest.approx(-1.0)
    assert u.max_joint_torque == pytest.approx(10.0 * 0.05 * 50)   # default 10 A


def test_position_hand_values():
    u = ROUND
    assert u.rad_per_count == pytest.approx(TWO_PI / 50000)
    assert u.rad_to_counts(1.0) == 7958                   # 7957.747
    assert u.rad_to_counts(math.pi / 2) == 12500
    assert u.counts_to_rad(12500) == pytest.approx(math.pi / 2)
    assert u.counts_to_rad(-50000) == pytest.approx(-TWO_PI)
    off = DriveUnits(encoder_counts_per_rev=1000, gear_ratio=50.0, position_offset=100,
                     direction=-1)
    assert off.rad_to_counts(0.0) == 100
    assert off.rad_to_counts(math.pi / 2) == 100 - 12500
    assert off.counts_to_rad(100 - 12500) == pytest.approx(math.pi / 2)


def test_velocity_hand_values():
    rpm = DriveUnits(encoder_counts_per_rev=1000, gear_ratio=50.0)
    assert rpm.rad_s_per_velocity_lsb == pytest.approx(TWO_PI / 60 / 50)
    assert rpm.velocity_to_rad_s(3000) == pytest.approx(TWO_PI)     # 60 motor rev/s
    assert rpm.rad_s_to_velocity(TWO_PI) == 3000
    assert rpm.rad_s_to_velocity(-1.0) == -477                      # -477.46
    cps = DriveUnits(encoder_counts_per_rev=1000, gear_ratio=50.0, velocity_unit='counts_per_s')
    assert cps.velocity_to_rad_s(50000) == pytest.approx(TWO_PI)
    assert cps.rad_s_to_velocity(1.0) == 7958
    mrpm = DriveUnits(gear_ratio=50.0, velocity_scale=0.001)
    assert mrpm.velocity_to_rad_s(3_000_000) == pytest.approx(TWO_PI)


def test_default_joint_scaling_figures():
    sh, el = DEFAULT_UNITS['shoulder'], DEFAULT_UNITS['elbow']
    assert sh.rated_torque_od == 177 and el.rated_torque_od == 88
    assert sh.torque_per_permille == pytest.approx(0.177e-3 * 160 * 0.75)
    assert el.torque_per_permille == pytest.approx(0.088e-3 * 100 * 0.75)
    assert sh.torque_to_permille(40.0) == 1883
    assert el.torque_to_permille(20.0) == 3030
    assert sh.max_joint_torque >= 40.0 and el.max_joint_torque >= 20.0


@pytest.mark.parametrize('direction', [1, -1])
@pytest.mark.parametrize('units', [ROUND, DEFAULT_UNITS['shoulder'], DEFAULT_UNITS['elbow']],
                         ids=['round', 'shoulder', 'elbow'])
def test_round_trips_within_half_an_lsb(units, direction):
    from dataclasses import replace
    u = replace(units, direction=direction, position_offset=1234)
    rng = np.random.default_rng(7)
    for tau in rng.uniform(-40, 40, 200):
        if abs(tau) / u.torque_per_permille < 32767:
            assert abs(u.permille_to_torque(u.torque_to_permille(tau)) - tau) \
                <= u.torque_per_permille / 2 + 1e-12
        if abs(tau) / u.torque_per_ma < 32767:
            assert abs(u.current_ma_to_torque(u.torque_to_current_ma(tau)) - tau) \
                <= u.torque_per_ma / 2 + 1e-12
    for q in rng.uniform(-3, 3, 200):
        assert abs(u.counts_to_rad(u.rad_to_counts(q)) - q) <= u.rad_per_count / 2 + 1e-12
    for qd in rng.uniform(-5, 5, 200):
        assert abs(u.velocity_to_rad_s(u.rad_s_to_velocity(qd)) - qd) \
            <= u.rad_s_per_velocity_lsb / 2 + 1e-12
    # the direction flips the drive-side sign of torque, position and speed together
    assert np.sign(u.torque_to_permille(1.0)) == direction
    assert np.sign(u.rad_to_counts(1.0) - 1234) == direction
    assert np.sign(u.rad_s_to_velocity(1.0)) == direction


def test_non_finite_is_refused():
    for bad in (math.nan, math.inf, -math.inf):
        for fn in (ROUND.torque_to_permille, ROUND.torque_to_current_ma, ROUND.rad_to_counts,
                   ROUND.rad_s_to_velocity):
            with pytest.raises(ValueError):
                fn(bad)


def test_round_half_away():
    assert [round_half_away(x) for x in (0.5, 1.5, 2.5, -0.5, -2.5, 0.49, -0.49)] \
        == [1, 2, 3, -1, -3, 0, 0]


@pytest.mark.parametrize('key,value,fragment', [
    ('gear_ratio', -1.0, 'units.gear_ratio: must be a positive'),
    ('gear_ratio', math.nan, 'units.gear_ratio'),
    ('gear_efficiency', 1.5, 'units.gear_efficiency: must be in (0, 1]'),
    ('torque_constant', 0.0, 'units.torque_constant'),
    ('rated_torque', 1e-9, 'units.rated_torque'),
    ('current_limit', True, 'units.current_limit'),
    ('encoder_counts_per_rev', 4096.0, 'units.encoder_counts_per_rev: must be a positive integer'),
    ('direction', 0, 'units.direction: must be 1 or -1'),
    ('position_offset', 2 ** 40, 'units.position_offset'),
    ('velocity_unit', 'rad_s', 'units.velocity_unit: must be one of'),
    ('velocity_scale', -0.001, 'units.velocity_scale'),
])
def test_units_validation_names_the_key(key, value, fragment):
    with pytest.raises(ValueError) as e:
        DriveUnits.from_mapping({key: value})
    assert fragment in str(e.value)


def test_from_mapping_prefix_and_unknown_key():
    with pytest.raises(ValueError, match=r'^hardware_bridge\.elbow\.gear_ratio: '):
        DriveUnits.from_mapping({'gear_ratio': 0}, where='hardware_bridge.elbow')
    with pytest.raises(ValueError, match=r'units\.gear: unknown drive unit key'):
        DriveUnits.from_mapping({'gear': 100})
    u = DriveUnits.from_mapping({'gear_ratio': 100, 'encoder_counts_per_rev': 2048})
    assert u.gear_ratio == 100.0 and isinstance(u.gear_ratio, float)
    j = JointConfig.from_mapping('elbow', {'node_id': 5, 'gear_ratio': 100})
    assert j.node_id == 5 and j.units.gear_ratio == 100.0
    for bad in (0, 128, 1.0, None):
        with pytest.raises(ValueError, match=r'elbow\.node_id'):
            JointConfig.from_mapping('elbow', {'node_id': bad})


@pytest.mark.parametrize('kwargs,fragment', [
    (dict(torque_limit=(40.0,)), 'bridge.torque_limit: must be 2'),
    (dict(torque_limit=(40.0, math.inf)), 'bridge.torque_limit'),
    (dict(torque_limit=(800.0, 20.0)), 'does not fit the INT16 target'),
    (dict(period=0.0), 'bridge.period'),
    (dict(torque_mode='position'), 'bridge.torque_mode'),
    (dict(safe_action='brake'), 'bridge.safe_action'),
    (dict(max_missed_responses=0), 'bridge.max_missed_responses'),
    (dict(heartbeat_timeout=0.005), 'bridge.heartbeat_timeout: must exceed'),
    (dict(master_node_id=1), 'bridge.master_node_id'),
    (dict(drive_consumer_timeout_ms=10), 'bridge.drive_consumer_timeout_ms'),
    (dict(overrun_periods=0.5), 'bridge.overrun_periods'),
    (dict(joint_limits=((0.0, 0.0), (-1.0, 1.0))), 'bridge.joint_limits'),
    (dict(joints=(JointConfig('a', 1), JointConfig('b', 1))), 'node ids must differ'),
])
def test_bridge_config_validation_names_the_key(kwargs, fragment):
    with pytest.raises(ValueError) as e:
        BridgeConfig(**kwargs)
    assert fragment in str(e.value)


def test_bridge_config_from_mapping():
    cfg = BridgeConfig.from_mapping({
        'channel': 'x', 'torque_limit': [30.0, 15.0],
        'joints': {'shoulder': {'node_id': 3, 'gear_ratio': 160.0},
                   'elbow': {'node_id': 4, 'gear_ratio': 100.0, 'rated_torque': 0.0883}}})
    assert cfg.names == ('shoulder', 'elbow')
    assert [j.node_id for j in cfg.joints] == [3, 4]
    assert cfg.torque_limit == (30.0, 15.0)
    with pytest.raises(ValueError, match=r'bridge\.joints\.elbow\.gear_efficiency'):
        BridgeConfig.from_mapping({'joints': {'shoulder': {'node_id': 3},
                                              'elbow': {'node_id': 4, 'gear_efficiency': 2}}})
    with pytest.raises(ValueError, match=r'bridge\.sync_hz: unknown bridge key'):
        BridgeConfig.from_mapping({'sync_hz': 250})
