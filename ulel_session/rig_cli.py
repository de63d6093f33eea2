"""``ulel-rig``: home the drives of a rig, and walk its bring-up as a checklist.

::

    ulel-rig home  --rig FILE [--joint J] [--virtual]
    ulel-rig check --rig FILE [--virtual] [--set key=value ...]

``home`` runs CiA 402 homing (:func:`ulel_sim.hardware.bringup.home`) on every joint (or
``--joint``), slowly, then writes each homed joint's ``position_offset`` back into the rig
file (the old one kept as ``FILE.bak``): the count at q = 0 once the counter is 0x607C at
the reference.

``check`` prints one line per item, what it found against what it expected, and exits 0
only when every item holds: bus up; per drive: answers at its node id, identity (0x1018),
object dictionary and PDO mapping, heartbeat, homing done, Operation enabled reachable,
encoder direction (a small test move: +/- a tenth of the torque limit on top of the
model's gravity torque, the speed change must have the torque's sign), inside its limits;
e-stop wired (torque zero at the SYNC after the stop). ``--virtual`` runs the rig file's
virtual drives in this process; ``--set <joint>.<fault>=<value>`` wires a fault into them:
``node_id=N`` (the drive sits at another id), ``direction=-1`` (encoder counting against
the motor), ``homed=false``, ``heartbeat=false``, ``refuse_enable=true``.

Exit codes: 0 all items hold / homed, 1 an item failed / homing failed, 2 bad arguments or
rig file (one line naming it).
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from ulel_sim.hardware.rig import RigPair

PROG = 'ulel-rig'
FAULTS = {'node_id': int, 'direction': int, 'homed': bool, 'heartbeat': bool,
          'refuse_enable': bool}


class UsageError(Exception):
    pass


def _bool(text):
    t = text.lower()
    if t in ('true', '1', 'yes'):
        return True
    if t in ('false', '0', 'no'):
        return False
    raise ValueError(text)


def parse_faults(items, rig) -> dict:
    """``['shoulder.direction=-1', ...]`` -> ``{joint: {fault: value}}`` (UsageError)."""
    out: dict = {}
    names = [j.name for j in rig.joints]
    for it in items or []:
        key, sep, val = it.partition('=')
        joint, _, fault = key.partition('.')
        if not sep or joint not in names or fault not in FAULTS:
            raise UsageError(f'--set {it}: expected <joint>.<fault>=<value>, joint one of '
                             f'{names}, fault one of {sorted(FAULTS)}')
        try:
            v = _bool(val) if FAULTS[fault] is bool else int(val)
        except ValueError:
            raise UsageError(f'--set {it}: {fault} takes '
                             f'{"true/false" if FAULTS[fault] is bool else "an integer"}')
        if fault == 'node_id' and not 1 <= v <= 127:
            raise UsageError(f'--set {it}: node_id in 1..127')
        if fault == 'direction' and v not in (1, -1):
            raise UsageError(f'--set {it}: direction is 1 or -1')
        out.setdefault(joint, {})[fault] = v
    return out


class RigSession(RigPair):
    """The rig's drives (virtual, with ``faults``, or on the rig file's bus) and a bridge."""

    def __init__(self, rig, virtual: bool, faults=None, q0=None):
        from ulel_sim.hardware.bridge import Bridge, BridgeConfig
        from ulel_sim.hardware.virtual_drive import VirtualDrives, unique_channel
        self.rig, self.virtual, self.faults = rig, virtual, faults or {}
        self.vd = None
        interface, channel = rig.interface, rig.channel
        if virtual:
            from ulel_sim.integrate import Plant
            from ulel_sim.model import ModelParams
            interface, channel = 'loopback', unique_channel('ulel-rig')
            lo, hi = rig.position_limits
            q0 = q0 if q0 is not None else [0.5 * (a + b) for a, b in zip(lo, hi)]
            self.plant = Plant(ModelParams(), dt=0.004, substeps=8, q0=q0,
                               torque_limit=rig.torque_limit)
            joints = []
            for j in rig.joint_configs:
                f = self.faults.get(j.name, {})
                joints.append(replace(j, node_id=f.get('node_id', j.node_id)))
            vj = [replace(j.virtual, homed=j.virtual.homed and self.faults.get(
                j.name, {}).get('homed', True)) for j in rig.joints]
            self.vd = VirtualDrives(self.plant, channel, joints, heartbeat_clock='timer',
                                    interface='loopback', rig=vj, faults=self.faults)
        self.br = Bridge(BridgeConfig(
            joints=rig.joint_configs, interface=interface, channel=channel,
            bitrate=rig.bitrate, torque_limit=rig.torque_limit, sdo_timeout=0.2,
            bringup_timeout=0.5, response_timeout=0.05 if virtual else 0.003,
            drive_consumer_timeout_ms=0 if virtual else 100))

    def joined(self):
        for j, f in self.faults.items():
            if self.vd is not None and f.get('heartbeat') is False:
                self.vd.stop_heartbeat(j)


# ------------------------------------------------------------------ home

def cmd_home(a) -> int:
    from ulel_sim.hardware import bringup
    from ulel_sim.hardware.bridge import BridgeError
    from ulel_sim.hardware.rigfile import load_rig, write_offsets
    rig = load_rig(a.rig, check_offset=False)
    joints = [a.joint] if a.joint else [j.name for j in rig.joints]
    for n in joints:
        if n not in [j.name for j in rig.joints]:
            raise UsageError(f'--joint {n}: the rig has {[j.name for j in rig.joints]}')
    with RigSession(rig, a.virtual) as s:
        try:
            bringup.configure(s.br, [(j.vendor_id, j.product_code) for j in rig.joints])
            got = bringup.home(s.br, joints, {j.name: j.homing for j in rig.joints},
                               pace=not a.virtual, log=lambda m: print(f'{PROG}: {m}'))
        except BridgeError as exc:
            print(f'{PROG}: homing failed: {exc}', file=sys.stderr)
            return 1
    offsets = {}
    for n in joints:
        j = rig.joint(n)
        offsets[n] = j.expected_offset()
        print(f'{PROG}: {n}: homed (counter {got[n]} just past the reference, home offset '
              f'{j.homing.home_offset}); position_offset {j.units.position_offset} -> '
              f'{offsets[n]}')
    bak = write_offsets(a.rig, offsets)
    print(f'{PROG}: wrote {a.rig} (old file: {bak})')
    return 0


# ------------------------------------------------------------------ check

class Checklist:
    def __init__(self):
        self.items: list[tuple[str, bool | None, str, str]] = []

    def add(self, name, ok, found, expected):
        self.items.append((name, ok, found, expected))
        mark = {True: 'ok  ', False: 'FAIL', None: 'skip'}[ok]
        print(f'[{mark}] {name}: found {found}; expected {expected}', flush=True)
        return ok

    @property
    def passed(self) -> bool:
        return all(ok for _, ok, _, _ in self.items)

    def failed(self) -> list[str]:
        return [n for n, ok, _, _ in self.items if not ok]


def _ticks(s, n, u_of, pace):
    """``n`` bridge ticks with torque ``u_of(result)``; the results."""
    out, r = [], s.br.last
    t_next = time.monotonic()
    for _ in range(n):
        r = s.br.tick(u_of(r))
        out.append(r)
        if pace:
            t_next += s.br.cfg.period
            time.sleep(max(0.0, t_next - time.monotonic()))
    return out


def run_check(rig, virtual: bool, faults=None) -> Checklist:
    """Walk the bring-up of ``rig``; every item printed as it is judged."""
    from ulel_sim.hardware import bringup
    from ulel_sim.hardware import od as OD
    from ulel_sim.hardware.bridge import BridgeError
    from ulel_sim.model import ModelParams, gravity_vector
    c = Checklist()
    names = [j.name for j in rig.joints]
    s = RigSession(rig, virtual, faults)
    with s:
        br = s.br
        try:
            br.open()
            c.add('bus up', True, f'{br.cfg.interface}:{br.cfg.channel}', 'the bus open')
        except Exception as exc:             # python-can: no such interface/channel
            c.add('bus up', False, str(exc), f'{br.cfg.interface}:{br.cfg.channel} open')
            return c
        answering = []
        for jt, j in zip(br.joints, rig.joints):
            try:
                dev = br._rd(jt, OD.DEVICE_TYPE)
                ok = dev & 0xFFFF == 0x0192
                c.add(f'{j.name} drive answers', ok, f'device type 0x{dev:08X} at node '
                      f'{j.node_id}', f'a CiA 402 drive (0x....0192) at node {j.node_id}')
                ident = (br._rd(jt, OD.IDENTITY, 1), br._rd(jt, OD.IDENTITY, 2))
                c.add(f'{j.name} identity', ident == (j.vendor_id, j.product_code),
                      f'vendor 0x{ident[0]:X} product 0x{ident[1]:X}',
                      f'vendor 0x{j.vendor_id:X} product 0x{j.product_code:X}')
                answering.append(ok)
            except BridgeError as exc:
                c.add(f'{j.name} drive answers', False, f'no answer ({exc})',
                      f'a CiA 402 drive at node {j.node_id}')
                answering.append(False)
        if not all(answering):
            c.add('bring-up', None, 'not run', 'every drive answering')
            return c
        try:
            bringup.configure(br)
        except BridgeError as exc:
            c.add('object dictionary and PDO mapping', False, str(exc), 'configured')
            return c
        rx, tx = OD.PDO_LAYOUT[br.cfg.torque_mode]
        for jt, j in zip(br.joints, rig.joints):
            want = [[(i << 16) | b for i, b in m] for m in tx]
            got = []
            for n in range(len(tx)):
                cnt = br._rd(jt, OD.TPDO_MAP + n, 0)
                got.append([br._rd(jt, OD.TPDO_MAP + n, k) for k in range(1, cnt + 1)])
            rated = br._rd(jt, OD.RATED_TORQUE)
            c.add(f'{j.name} object dictionary and PDO mapping',
                  got == want and rated == j.units.rated_torque_od,
                  f'0x6076 = {rated}, TPDO maps {[[hex(x) for x in m] for m in got]}',
                  f'0x6076 = {j.units.rated_torque_od}, {[[hex(x) for x in m] for m in want]}')
        _ticks(s, 60, lambda r: np.zeros(2), pace=True)      # heartbeats come in
        now = br.clock()
        for jt, j in zip(br.joints, rig.joints):
            age = None if jt.hb_time is None else now - jt.hb_time
            c.add(f'{j.name} heartbeat', age is not None and age <= br.cfg.heartbeat_timeout,
                  'none' if age is None else f'last {age * 1e3:.0f} ms ago',
                  f'one every {br.cfg.heartbeat_period_ms} ms (timeout '
                  f'{br.cfg.heartbeat_timeout * 1e3:.0f} ms)')
        homed = bringup.referenced(br)
        for j, h in zip(rig.joints, homed):
            c.add(f'{j.name} homing done', h, 'referenced' if h else 'not referenced '
                  '(statusword bit 15 clear)', 'referenced (ulel-rig home)')
        q0 = br.last.q
        lo, hi = rig.position_limits
        for i, j in enumerate(rig.joints):
            c.add(f'{j.name} limits', bool(lo[i] <= q0[i] <= hi[i]), f'q = {q0[i]:.4f} rad',
                  f'inside [{lo[i]}, {hi[i]}] rad, torque limit {j.torque_limit} N m')
        if not all(homed):
            c.add('torque checks', None, 'not run', 'every joint homed')
            return c
        try:
            bringup.enable(br, rig.position_limits)
            c.add('Operation enabled', True, ', '.join(f'{n} operation enabled'
                                                       for n in names), 'every drive')
        except BridgeError as exc:
            c.add('Operation enabled', False, str(exc), 'every drive in operation enabled')
            return c
        p = ModelParams().as_array()
        g = (lambda r: gravity_vector(p, r.q))
        test = 0.1 * np.asarray(rig.torque_limit)
        dv = []
        for sign in (1.0, -1.0):
            res = _ticks(s, 25, lambda r: g(r) + sign * test, pace=True)
            dv.append(res[-1].qd - res[0].qd)
        d = dv[0] - dv[1]
        for i, j in enumerate(rig.joints):
            c.add(f'{j.name} encoder direction', bool(d[i] > 0),
                  f'speed change {d[i]:+.3f} rad/s for +{test[i]:.1f} N m against -',
                  'the sign of the torque (+)')
        if virtual:
            k_stop = s.vd.sync_count
        br.enter_safe_state('/estop')            # what the node does on /estop
        res = _ticks(s, 3, g, pace=True)
        if virtual:
            rec = [r for r in s.vd.records if r.k >= k_stop]
            found = rec[0].applied if rec else None
            ok = rec and np.all(rec[0].applied == 0.0)
        else:
            found = res[1].effort
            ok = np.all(res[0].commanded == 0.0) and np.allclose(found, 0.0, atol=0.05)
        c.add('e-stop wired', bool(ok), f'torque {found} N m at the SYNC after the stop',
              'zero within one period')
    return c


def cmd_check(a) -> int:
    from ulel_sim.hardware.rigfile import load_rig
    rig = load_rig(a.rig)
    faults = parse_faults(a.set, rig)
    if faults and not a.virtual:
        raise UsageError('--set: faults are wired into the virtual rig only (add --virtual)')
    c = run_check(rig, a.virtual, faults)
    if c.passed:
        print(f'{PROG}: every item holds ({len(c.items)})')
        return 0
    print(f'{PROG}: failed: {", ".join(c.failed())}', file=sys.stderr)
    return 1


def main(argv=None) -> int:
    from ulel_sim.hardware.rigfile import RigFileError
    ap = argparse.ArgumentParser(prog=PROG, description=__doc__.split('\n\n')[0])
    sub = ap.add_subparsers(dest='cmd', required=True)
    h = sub.add_parser('home', help='home the drives, write the offsets into the rig file')
    h.add_argument('--rig', required=True, help='rig file (config/rig_<name>.yaml)')
    h.add_argument('--joint', help='only this joint')
    h.add_argument('--virtual', action='store_true', help="the rig file's virtual drives")
    k = sub.add_parser('check', help='walk the bring-up, print a checklist')
    k.add_argument('--rig', required=True, help='rig file (config/rig_<name>.yaml)')
    k.add_argument('--virtual', action='store_true', help="the rig file's virtual drives")
    k.add_argument('--set', action='append', metavar='JOINT.FAULT=VALUE',
                   help=f'a fault of the virtual rig ({", ".join(sorted(FAULTS))})')
    a = ap.parse_args(argv)
    try:
        return cmd_home(a) if a.cmd == 'home' else cmd_check(a)
    except (UsageError, RigFileError) as exc:
        print(f'{PROG}: error: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
