"""The bridge's pure parts, without a bus: its last-line torque filter (the plant's own),
the cyclic PDO codec against python-canopen's encoding, and the object dictionary's EDS."""
import math

import canopen
import numpy as np
import pytest

from ulel_sim.hardware import od as OD
from ulel_sim.hardware.bridge import limit_torque
from ulel_sim.integrate import Plant
from ulel_sim.model import ModelParams


def test_limit_torque_is_plant_limit_torque():
    from ulel_sim import integrate
    assert limit_torque is integrate.limit_torque         # one last-line filter, not a copy
    p = Plant(ModelParams(), dt=0.004, torque_limit=(40.0, 20.0))
    rng = np.random.default_rng(3)
    specials = [math.nan, math.inf, -math.inf, 1e300, -1e300, 0.0, -0.0]
    for _ in range(300):
        u = rng.normal(0, 40, 2)
        u[rng.random(2) < 0.3] = rng.choice(specials)
        np.testing.assert_array_equal(limit_torque(u, (40.0, 20.0)), p.limit_torque(u))


def test_pdo_struct_gives_python_canopens_bytes():
    """The bridge's cyclic codec packs what python-canopen's per-variable encoding gives,
    for every PDO of both torque modes, at the ends of each type's range."""
    od = OD.make_od(1)
    rng = np.random.default_rng(7)
    ranges = {'b': (-128, 127), 'B': (0, 255), 'h': (-32768, 32767), 'H': (0, 65535),
              'i': (-2**31, 2**31 - 1), 'I': (0, 2**32 - 1)}
    for rx, tx in OD.PDO_LAYOUT.values():
        for entries in rx + tx:
            st = OD.pdo_struct(entries, od)
            codes = st.format.lstrip('<')
            assert len(codes) == len(entries)
            for trial in range(20):
                vals = [int(rng.integers(*ranges[c], endpoint=True)) if trial > 1
                        else ranges[c][trial] for c in codes]
                want = b''.join(od[i].encode_raw(v) for (i, _), v in zip(entries, vals))
                assert st.pack(*vals) == want
                assert list(st.unpack(want)) == vals


def test_pdo_struct_refuses_a_mapping_it_cannot_pack():
    od = OD.make_od(1)
    with pytest.raises(ValueError, match='0x6041:0 .*12 bits'):
        OD.pdo_struct([(OD.STATUSWORD, 12)], od)


def test_od_exports_an_eds_that_reimports(tmp_path):
    path = tmp_path / 'drive.eds'
    OD.write_eds(path, node_id=1, rated_torque_od=88)
    od = canopen.import_od(str(path), 5)
    assert od[OD.TPDO_COMM][1].default == 0x185            # $NODEID relative COB-IDs
    assert od[OD.RPDO_COMM][1].default == 0x205
    assert od[OD.TPDO_COMM + 1][1].default == 0x80000285   # not valid until configured
    assert od[OD.RATED_TORQUE].default == 88
    for index in (0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6076, 0x6077,
                  0x1017, 0x1600, 0x1A00):
        assert index in od
