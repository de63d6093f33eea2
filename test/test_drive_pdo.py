"""The virtual drives' PDO codec (``ulel_sim.hardware.drive_pdo``) against python-canopen's
per-variable path, on both in-process buses (the ``bus`` fixture of test_bridge_virtual)."""
import numpy as np
import pytest

from ulel_sim.hardware import drive_pdo
from ulel_sim.hardware import od as OD
from ulel_sim.hardware.cia402 import State

from test_bridge_virtual import rig, tick  # noqa: F401
from test_bridge_virtual import bus  # noqa: F401  (fixture)

OE = State.OPERATION_ENABLED


def _drive_state(d):
    return (d.sm.state, d.sm.fault_code, d.mode, d.cw_prev, d.pdo_dirty, d.consumer,
            d.consumer_last, d.homed)


@pytest.mark.parametrize('mode', ['cst', 'current'])
def test_an_rpdo_cut_by_offsets_is_python_canopens_rpdo(mode):
    """The drives cut a received RPDO into its objects by byte offsets; driven with the
    same torques, and then with the controlword of a quick stop, drives whose codec is
    switched off (python-canopen's ``PdoVariable`` path for every frame) end in the same
    state, store and SYNC records."""
    rng = np.random.default_rng(11)
    us = rng.uniform(-30.0, 30.0, (40, 2)) * np.array([1.0, 0.5])
    runs = []
    for fast in (True, False):
        with rig(torque_mode=mode) as (br, vd, clock):
            if not fast:
                for d in vd._drives:
                    d.rpdo_codec = [(n, m, None, objs) for n, m, _, objs in d.rpdo_codec]
            else:
                assert all(size == 4 for d in vd._drives for _, _, size, _ in d.rpdo_codec)
            for u in us:
                tick(br, clock, u)
            br.enter_safe_state('test: quick stop')
            for _ in range(3):
                tick(br, clock, [1.0, 1.0])
            runs.append(([(r.target, r.applied.tolist(), r.states) for r in vd.records],
                         [_drive_state(d) for d in vd._drives],
                         [{i: dict(s) for i, s in d.node.data_store.items()}
                          for d in vd._drives]))
    assert runs[0] == runs[1]
    assert runs[0][1][0][0] is not OE                # the quick stop reached the drives


def test_rpdo_objects_stored_directly_have_no_write_effect():
    """What the fast RPDO path puts straight into the store is exactly what no write
    callback acts on: writing each of them through ``set_data`` changes no drive state."""
    with rig() as (br, vd, clock):
        for d in vd._drives:
            for index in drive_pdo.PLAIN_RPDO_OBJECTS:
                before = _drive_state(d)
                for raw in (0, 1, -1, 32767, -32768):
                    d.node.set_data(index, 0, d.od_var[index].encode_raw(raw))
                    assert _drive_state(d) == before
                    assert vd._stored(d, index) == raw
        # and the controlword, not plain, does act through its callback
        d = vd._drives[0]
        before = _drive_state(d)
        d.node.set_data(OD.CONTROLWORD, 0, (0x06).to_bytes(2, 'little'))   # shutdown
        assert _drive_state(d) != before
