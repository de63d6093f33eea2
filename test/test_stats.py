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


def test_cycle_stats_brief_is_the_whole_runs_mean_and_max_without_the_rings():
    c = CycleStats(0.004, keep=2)            # a ring smaller than the run: brief is not it
    for per, lat, tick in ((None, 1e-3, 1e-4), (0.005, None, 2e-4), (0.003, 2e-3, 3e-4),
                           (0.0042, 4e-3, 1e-4)):
        c.add(per, lat, tick)
    b = c.brief()
    assert_allclose(b['period'], (12.2 / 3, 5.0), rtol=0, atol=1e-12)
    assert_allclose(b['jitter'], ((1.0 + 1.0 + 0.2) / 3, 1.0), rtol=0, atol=1e-12)
    assert_allclose(b['latency'], (7.0 / 3, 4.0), rtol=0, atol=1e-12)
    assert_allclose(b['tick'], (0.175, 0.3), rtol=0, atol=1e-12)
    s = c.summary()                          # the same maxima as the full summary
    assert_allclose([s[k]['max'] for k in ('period', 'jitter', 'latency', 'tick')],
                    [b[k][1] for k in ('period', 'jitter', 'latency', 'tick')], rtol=0,
                    atol=1e-12)
    assert CycleStats(0.004).brief() == {}


def test_ring_recent_is_the_newest_samples_wherever_the_ring_wrapped():
    rng = np.random.default_rng(3)
    x = rng.normal(size=23)
    for size, recent in ((8, 3), (8, 7), (8, 8), (16, 5), (32, 10)):
        r = RingStats(size=size)
        for n, v in enumerate(x, 1):
            r.add(v)
            want = x[max(0, n - min(recent, size)):n]
            got = r.summary(recent=recent)
            assert_allclose(got['p50'], np.percentile(want, 50), rtol=0, atol=1e-15)
            assert_allclose(got['p99'], np.percentile(want, 99), rtol=0, atol=1e-15)


def test_quantiles_are_numpys_linear_percentiles():
    from ulel_session.stats import quantiles
    rng = np.random.default_rng(11)
    for n in (1, 2, 3, 10, 1024, 1025):
        v = rng.exponential(size=n)
        assert_allclose(quantiles(v, (0.0, 0.5, 0.99, 1.0)),
                        np.percentile(v, (0, 50, 99, 100)), rtol=1e-15, atol=0)
