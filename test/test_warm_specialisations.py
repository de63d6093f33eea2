"""A node's warm-up leaves no numba kernel to compile or load in the session: the first
steps fed through the wire's own decoders (the graph's bytes and another writer's) find
every specialisation they call already there. A new one costs the loop a compilation or
a cache load (a real-time controller's first answer was 11-21 ms late for one).

Each case runs in a fresh interpreter: in the test process other tests have run the same
kernels with other argument types already, which would hide a missing one."""
from __future__ import annotations

import copy
import importlib
import json
import subprocess
import sys
import types

import numpy as np
from numba.core.registry import CPUDispatcher
from rclpy.serialization import serialize_message

from ulel_control.controller_node import StSmcController
from ulel_pso.gain_server_node import PsoGainServer
from ulel_session import batch, factory
from ulel_session import wire as W
from ulel_session.warmup import KERNEL_MODULES

DT = 0.004
PERIOD = W.dt_ns(DT)


def specialisations() -> dict:
    """Every numba kernel of the project -> the signatures it has now."""
    out = {}
    for rel in KERNEL_MODULES:
        mod = importlib.import_module(rel[:-3].replace('/', '.'))
        for name, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher):
                out[f'{mod.__name__}.{name}'] = set(obj.signatures)
    return out


def new_since(before: dict) -> dict:
    now = specialisations()
    return {k: v - before.get(k, set()) for k, v in now.items() if v - before.get(k, set())}


def wire_inputs(k, q, qd, ref, eff, foreign):
    """The controller's inputs of sample ``k`` as its subscriptions decode them."""
    js = W.JointStateEncoder(DT, raw=True).msg(k, q, qd, eff)
    enc = W.REFERENCE_LAYOUT.encoder(raw=True)
    rb = W.encode_reference(enc, k, DT, ref)
    if foreign:                       # another writer's bytes: the decoders' full checks
        js = serialize_message(W.JointStateEncoder(DT).msg(k, q, qd, eff)) + bytes(0)
        rb = rb + bytes(4)
    k1, q1, qd1, e1 = W.decode_joint_state(js, PERIOD)
    k2, r = W.decode_reference(rb, DT)
    assert k1 == k2 == k
    return q1, qd1, r, e1


def controller_case():
    for delay in (0, 1, 2):
        cfg = batch.session_config('paper', 'adaptive', 'none', duration=1.0, seed=0,
                                   sets={'plant.command_delay_samples': delay})
        StSmcController._warm_up(types.SimpleNamespace(cfg=cfg))
        before = specialisations()
        ctrl = factory.make_controller(copy.deepcopy(cfg))
        ref = np.array([[0.5, 0.4], [0.1, -0.1], [0.0, 0.2]])
        for k in range(6):
            q, qd, r, eff = wire_inputs(k, (0.5 + 1e-4 * k, 0.4), (0.1, -0.1), ref,
                                        (1.0 + k, 0.5), foreign=k % 2 == 1)
            out = ctrl.step(q, qd, r, eff)
            assert np.all(np.isfinite(out.u))
        new = new_since(before)
        if new:
            return {f'delay {delay}: {k}': sorted(map(str, v)) for k, v in new.items()}
    return {}


def gain_server_case():
    cfg = batch.session_config('paper', 'adaptive', 'none', duration=1.0, seed=0,
                               sets={'plant.command_delay_samples': 1})
    ctrl = factory.make_controller(copy.deepcopy(cfg))
    ref = np.array([[0.5, 0.4], [0.1, -0.1], [0.0, 0.2]])
    enc = W.CONTROLLER_STATE_LAYOUT.encoder(raw=True)
    msgs = []                         # the controller's /controller_state, own and foreign
    for k, foreign in ((0, False), (1, True)):
        q, qd = np.array([0.5, 0.4]), np.array([0.1, -0.1])
        out = ctrl.step(q, qd, ref, (1.0, 0.5))
        b = W.encode_controller_state(enc, k, DT, q, qd, ref, out)
        msgs.append(b + bytes(4) if foreign else b)
    PsoGainServer._warm_up(types.SimpleNamespace(cfg=cfg), repeats=1)
    before = specialisations()
    pso = factory.make_pso(copy.deepcopy(cfg))
    for b in msgs:
        st = W.decode_controller_state(b, DT)
        res = pso.update(st.gains, st.q, st.qd, st.ref, st.z_prev, st.u)
        assert np.all(np.isfinite(res.gains))
    return {k: sorted(map(str, v)) for k, v in new_since(before).items()}


def fresh(case: str) -> dict:
    r = subprocess.run([sys.executable, __file__, case], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_controller_warm_up_covers_the_first_wire_steps():
    assert fresh('controller') == {}


def test_gain_server_warm_up_covers_the_first_wire_update():
    assert fresh('gain_server') == {}


if __name__ == '__main__':
    print(json.dumps({'controller': controller_case,
                      'gain_server': gain_server_case}[sys.argv[1]]()))
