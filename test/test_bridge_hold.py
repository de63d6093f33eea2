"""The managed bridge between activation and the session's first command: it holds the
simulated arm against the nominal model's gravity (a torque-mode drive has no hold of its
own; with zero torque the arm fell 5-124 mrad before the session's first state)."""
from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from test_bridge_virtual import _graph


@pytest.mark.parametrize('hold', [True, False])
def test_active_bridge_holds_the_arm_until_the_session_starts(ros_context, executor, hold):
    """Active, waiting for the graph: the idle tick gives the nominal model's gravity and
    the simulated arm stays (the virtual rig is the nominal model); without it, it falls."""
    from conftest import spin_until

    from ulel_session import factory
    from ulel_sim.model import gravity_vector
    hw = _graph(ros_context, 2.0, graph=False)   # the session never starts: it waits
    try:
        assert hw.active and not hw.started
        if not hold:
            hw.hold_torque = lambda r: np.zeros(2)
        q0, c0 = hw.drives.plant.q.copy(), hw.bridge.counters['cycles']
        executor.add_node(hw)
        assert spin_until(executor, lambda: hw.bridge.counters['cycles'] >= c0 + 100, 30.0)
        moved = np.abs(hw.drives.plant.q - q0)
        if not hold:
            assert np.any(moved > 1e-2), moved
            return
        assert not hw.started and np.all(moved < 1e-4), moved    # the encoder's rounding
        g = gravity_vector(factory.nominal_params(hw.cfg).as_array(), hw.drives.plant.q)
        assert_allclose(hw.drives.records[-1].applied, g, rtol=0.0, atol=0.01)  # per mille
    finally:
        hw.close()
