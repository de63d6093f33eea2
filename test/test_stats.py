"""RingStats and the bridge's CycleStats (one ring implementation, ulel_session.stats)."""
import numpy as np
from numpy.testing import assert_allclose

from ulel_session import graph as G
from ulel_session.stats import CycleStats, RingStats


def test_ring_keeps_the_newest_samples_and_whole_run_count_mean_max():
    r = RingStats(size=4)
    for x in (5.0, 1.0, 2.0, 3.0, 4.0, 0.5):
        r.add(x)
    assert r.n == 6 and r.max == 5.0
    assert sorted(r.values()) == [0.5, 2.0, 3.0, 4.0]        # 5.0 and 1.0 overwritten
    s = r.summary()
    assert_allclose(s['mean'], 15.5 / 6, rtol=0, atol=1e-15)
    assert s['max'] == 5.0 and s['p50'] == 2.5
    # recent=2: the two newest samples (4.0, 0.5), oldest-first order of a wrapped ring
    assert r.summary(recent=2)['p50'] == 2.25 and r.summary(recent=2)['count'] == 6
    assert RingStats().summary() == {'count': 0}
    assert G.RingStats is RingStats                              # the nodes' name


def test_cycle_stats_figures_in_ms_jitter_from_the_nominal_period():
    c = CycleStats(0.004, keep=8)
    for per, lat, tick in ((None, 1e-3, 1e-4), (0.005, None, 2e-4), (0.003, 2e-3, 3e-4)):
        c.add(per, lat, tick)
    s = c.summary()
    assert s['nominal_ms'] == 4.0
    assert s['period']['n'] == 2 and s['latency']['n'] == 2 and s['tick']['n'] == 3
    assert_allclose([s['period']['min'], s['period']['max'], s['period']['mean']],
                    [3.0, 5.0, 4.0], rtol=0, atol=1e-12)
    assert_allclose([s['jitter']['mean'], s['jitter']['max']], [1.0, 1.0], rtol=0, atol=1e-12)
    assert_allclose(s['latency']['p50'], 1.5, rtol=0, atol=1e-12)
    assert_allclose(s['tick']['max'], 0.3, rtol=0, atol=1e-12)
    assert_allclose(c.values('tick'), np.array([1e-4, 2e-4, 3e-4]), rtol=0, atol=0)
    assert CycleStats(0.004).summary()['period'] == {'n': 0}
