"""The bridge's policy for a late cycle (ulel_sim.hardware.gaps), on given cycle times: a gap
is ridden through, a burst limps until the loop holds again, a loss latches."""
import pytest

from ulel_sim.hardware.gaps import GAP, LIMP, LOSS, OK, GapPolicy

T = 0.004


def feed(policy, dts, start=0):
    return [policy.observe(start + i, dt).kind for i, dt in enumerate(dts)]


def test_on_time_cycles_are_ok_and_the_first_has_no_period():
    p = GapPolicy(T, grace_cycles=0)
    assert feed(p, [None] + [T] * 10 + [1.5 * T]) == [OK] * 12
    assert p.counters == {'gaps': 0, 'limp_entries': 0, 'limp_cycles': 0}


def test_one_gap_of_any_length_below_the_loss_limit_is_ridden_through():
    for late in (1.6, 5.0, 12.5, 19.9):          # 12.5 periods latched before this policy
        p = GapPolicy(T, grace_cycles=0)
        kinds = feed(p, [T] * 5 + [late * T] + [T] * 5)
        assert kinds == [OK] * 5 + [GAP] + [OK] * 5, late
        assert p.counters['gaps'] == 1 and not p.limp
        assert p.gap_max == pytest.approx(late * T)


def test_a_gap_beyond_the_loss_limit_is_a_loss():
    p = GapPolicy(T, overrun_periods=20.0, grace_cycles=0)
    v = p.observe(3, 20.5 * T)
    assert v.kind == LOSS and 'loss limit 80.0 ms' in v.text and '82.0 ms' in v.text


def test_the_first_cycles_are_not_judged():
    p = GapPolicy(T, grace_cycles=25)
    assert p.observe(3, 50 * T).kind == OK           # bring-up: a slow first SYNC
    assert p.observe(25, 50 * T).kind == LOSS


def test_a_burst_limps_until_recover_cycles_come_on_time():
    p = GapPolicy(T, burst_late_periods=10.0, burst_window=100, recover_cycles=5,
                  grace_cycles=0)
    # three gaps of 4 periods stale each: 12 > 10 periods within the window
    kinds = feed(p, [T, 5 * T, T, 5 * T, T, 5 * T])
    assert kinds == [OK, GAP, OK, GAP, OK, LIMP]
    assert p.limp and p.counters['limp_entries'] == 1
    kinds = feed(p, [T] * 6, start=6)
    assert kinds == [LIMP] * 4 + [OK, OK]            # the 5th on-time cycle ends it
    assert not p.limp and p.counters['limp_cycles'] == 5


def test_a_gap_while_limping_restarts_the_recovery():
    p = GapPolicy(T, burst_late_periods=5.0, burst_window=100, recover_cycles=3,
                  grace_cycles=0)
    assert feed(p, [T, 7 * T]) == [OK, LIMP]
    # the gap (3 periods) while limping: three on-time cycles after it, not before
    assert feed(p, [T, T, 3 * T, T, T, T, T], start=2) == [LIMP] * 5 + [OK, OK]
    assert p.counters['limp_entries'] == 1


def test_gaps_spread_beyond_the_window_never_burst():
    p = GapPolicy(T, burst_late_periods=10.0, burst_window=50, grace_cycles=0)
    kinds = []
    for n in range(10):                              # a 7-period gap every 60 cycles
        kinds += feed(p, [T] * 59 + [8 * T], start=n * 60)
    assert LIMP not in kinds and kinds.count(GAP) == 10
    assert p.recent_late == pytest.approx(7 * T)     # only the newest is in the window


def test_a_loss_while_limping_is_still_a_loss():
    p = GapPolicy(T, burst_late_periods=2.0, grace_cycles=0)
    assert feed(p, [T, 4 * T]) == [OK, LIMP]
    assert p.observe(2, 21 * T).kind == LOSS
