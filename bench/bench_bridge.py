"""Benchmark of the CANopen bridge against the virtual drives, in real time at 250 Hz.

Three parts, all in one process (bridge + virtual drives on an in-process bus, ``--bus``
loopback (default) or python-can's threaded virtual; the
drives' heartbeats on wall-clock timers, the bridge's heartbeat consumed by the drives):

1. **cycle**: ``--duration`` s (default 20) of the paper reference (Eq. 16) under the
   classic super-twisting controller, ticked by an absolute-deadline scheduler; prints the
   cycle period, jitter (|period - 4 ms|), SYNC -> TPDO latency, time inside ``tick()``,
   missed answers and overruns, and the tracking error against the same run on
   ``integrate.Plant`` directly;
2. **emcy**: ``--faults`` drive faults injected from another thread at random instants;
   reaction in SYNC cycles from the fault to zero torque at every drive (counted on the
   drives' SYNC records), and in ms from the fault to the bridge's safe state;
3. **heartbeat**: ``--hb-trials`` heartbeat losses; reaction in cycles from the expiry of
   the heartbeat timeout to zero torque;
4. **cost**: ``--cost-ticks`` ticks on each bus on a manual clock (no scheduler): CPU per
   tick of the bridge + drives on the loopback bus against python-can's virtual bus, the
   baseline, in this process.

Usage::

    python bench/bench_bridge.py [--duration 20] [--faults 20] [--hb-trials 5] [--json out.json]
        [--response-timeout-ms 3] [--max-missed 3] [--spin-us 500] [--no-gc-freeze]
        [--bus loopback|virtual] [--cost-ticks 3000]
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import random
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ulel_control.st_smc import SuperTwistingController  # noqa: E402
from ulel_sim.hardware.rig import virtual_rig  # noqa: E402
from ulel_sim.integrate import Plant  # noqa: E402
from ulel_sim.model import ModelParams  # noqa: E402
from ulel_sim.scenarios import paper_reference  # noqa: E402

DT = 0.004


def ref_at(k):
    q, qd, qdd = paper_reference(float(k * DT))
    return np.array([q, qd, qdd])


def make_plant():
    return Plant(ModelParams(), dt=DT, substeps=8, q0=ref_at(0)[0], torque_limit=(40.0, 20.0))


def classic():
    return SuperTwistingController(ModelParams(), 'classic', gains=(6.0, 4.0, 6.0, 4.0),
                                   lam=5.0, dt=DT, torque_limit=(40.0, 20.0))


class Scheduler:
    """Absolute deadlines ``t0 + k * DT``: sleep, then yield-spin the last ``spin`` s."""

    def __init__(self, spin: float):
        self.spin = spin
        self.t0 = time.monotonic()
        self.k = 0

    def wait(self):
        self.k += 1
        target = self.t0 + self.k * DT
        rest = target - time.monotonic()
        if rest > self.spin:
            time.sleep(rest - self.spin)
        while time.monotonic() < target:
            time.sleep(0)
        if time.monotonic() - target > DT:         # far behind: do not try to catch up
            self.t0 = time.monotonic() - self.k * DT


def run_plant(n):
    p, c, qs = make_plant(), classic(), []
    for k in range(n):
        q, qd = p.measure()
        qs.append(q)
        p.step(c.step(q, qd, ref_at(k)).u)
    return np.array(qs)


def fig(a, scale=1.0):
    a = np.asarray(a, dtype=float) * scale
    if not a.size:
        return {'n': 0}
    return {'n': int(a.size), 'mean': float(a.mean()), 'std': float(a.std()),
            'p50': float(np.percentile(a, 50)), 'p99': float(np.percentile(a, 99)),
            'max': float(a.max()), 'min': float(a.min())}


def tick_cost(bus: str, n: int) -> tuple[float, float]:
    """CPU and wall time (us) of one ``Bridge.tick`` with the drives' SYNC handling on
    ``bus``, on a manual clock (no scheduler, heartbeats clocked by SYNC): the cost of the
    bus and the PDO path alone, after 200 ticks of warm-up."""
    t = [0.0]
    with virtual_rig(make_plant(), bus=bus, clock=lambda: t[0], prefix='ulel-cost',
                     response_timeout=1.0, drive_consumer_timeout_ms=0,
                     heartbeat_period_ms=20) as (br, _):
        for i in range(200 + n):
            if i == 200:
                c0, w0 = time.process_time(), time.perf_counter()
            t[0] += DT
            br.tick((5.0, 2.0))
    return ((time.process_time() - c0) / n * 1e6, (time.perf_counter() - w0) / n * 1e6)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--duration', type=float, default=20.0)
    ap.add_argument('--faults', type=int, default=20)
    ap.add_argument('--hb-trials', type=int, default=5)
    ap.add_argument('--spin-us', type=float, default=500.0)
    ap.add_argument('--response-timeout-ms', type=float, default=3.0)
    ap.add_argument('--max-missed', type=int, default=3)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--no-gc-freeze', action='store_true')
    ap.add_argument('--bus', choices=('loopback', 'virtual'), default='loopback',
                    help='in-process bus of the drives (ulel_sim.hardware.loopback, or '
                    "python-can's threaded virtual)")
    ap.add_argument('--cost-ticks', type=int, default=3000,
                    help='then the per-tick cost on both buses, manual clock (0: skip)')
    ap.add_argument('--json', type=Path)
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)

    loadavg = os.getloadavg()
    with virtual_rig(make_plant(), bus=args.bus, heartbeat_clock='timer', start=False,
                     prefix='ulel-bench', response_timeout=args.response_timeout_ms * 1e-3,
                     max_missed_responses=args.max_missed) as (br, vd):
        cfg = br.cfg
        out = {'config': {'bus': args.bus, 'period_ms': DT * 1e3,
                          'response_timeout_ms': args.response_timeout_ms,
                          'heartbeat_period_ms': cfg.heartbeat_period_ms,
                          'heartbeat_timeout_ms': cfg.heartbeat_timeout * 1e3,
                          'overrun_periods': cfg.overrun_periods, 'spin_us': args.spin_us,
                          'max_missed_responses': args.max_missed,
                          'gc_freeze': not args.no_gc_freeze,
                          'python': sys.version.split()[0], 'cpus': os.cpu_count(),
                          'loadavg_before': loadavg}}
        t = time.perf_counter()
        m = br.start()
        out['start_ms'] = (time.perf_counter() - t) * 1e3
        if not args.no_gc_freeze:                   # as hardware_bridge does after bring-up
            gc.collect()
            gc.freeze()

        # ---------------------------------------------------------------- 1. cycle
        n = int(round(args.duration / DT))
        c = classic()
        qs = []
        sched = Scheduler(args.spin_us * 1e-6)
        m = br.tick([0.0, 0.0])                     # SYNC 0 -> x(t_0) (drives answer at SYNC)
        for k in range(n):
            qs.append(m.q)
            u = c.step(m.q, m.qd, ref_at(k)).u      # acts from SYNC k+1 on
            sched.wait()
            m = br.tick(u)
        cyc = br.stats.summary()
        cycle_counters = dict(br.counters)
        cycle_reasons = list(br.reasons[:5])
        qb = np.array(qs)

        def keep_running(ticks, u=(2.0, 1.0)):
            nonlocal m
            for _ in range(ticks):
                sched.wait()
                m = br.tick(u)

        def rearm():
            ok, msg = br.request_rearm()
            assert ok, msg
            for _ in range(cfg.rearm_timeout_cycles):
                keep_running(1)
                if not br.safe:
                    return
            raise RuntimeError(f'rearm failed: {br.rearm_status}')

        if br.safe:
            rearm()

        # ---------------------------------------------------------------- 2. emcy
        cyc_to_zero, ms_to_safe, cyc_cmd = [], [], []
        for trial in range(args.faults):
            keep_running(25 + rng.randrange(25))
            joint = rng.choice(['shoulder', 'elbow'])
            mark = {}

            def inject():
                with vd._lock:
                    mark['k'] = vd.sync_count       # the next SYNC is the first after it
                    mark['t'] = time.monotonic()
                    vd.inject_fault(joint, 0x2310)

            timer = threading.Timer(rng.uniform(0.0, DT), inject)
            timer.start()
            safe_at = None
            for i in range(20):
                keep_running(1)
                if br.safe and safe_at is None:
                    safe_at = time.monotonic()
                    cmd_cycle = i
            timer.join()
            k0 = mark['k']
            zero = next(r.k for r in vd.records if r.k >= k0 and np.all(r.applied == 0.0))
            cyc_to_zero.append(zero - k0)
            ms_to_safe.append((safe_at - mark['t']) * 1e3)
            cyc_cmd.append(cmd_cycle)
            rearm()
        out['emcy'] = {'trials': args.faults,
                       'cycles_fault_to_zero_torque_all_drives': fig(cyc_to_zero),
                       'ms_fault_to_bridge_safe': fig(ms_to_safe),
                       'histogram_cycles': {str(v): cyc_to_zero.count(v)
                                            for v in sorted(set(cyc_to_zero))}}

        # ---------------------------------------------------------------- 3. heartbeat
        hb_cycles, hb_ms = [], []
        for trial in range(args.hb_trials):
            keep_running(30)
            joint = rng.choice(['shoulder', 'elbow'])
            j = 0 if joint == 'shoulder' else 1
            vd.stop_heartbeat(joint)
            last_hb = br.joints[j].hb_time
            for _ in range(100):
                keep_running(1)
                if br.safe:
                    break
                last_hb = br.joints[j].hb_time
            assert br.safe and 'heartbeat lost' in br.reason, br.reason
            t_safe = br._last_tick                  # clock of the tick that detected it
            expired_at = last_hb + cfg.heartbeat_timeout
            hb_cycles.append((t_safe - expired_at) / DT)
            hb_ms.append((t_safe - last_hb) * 1e3)
            k_safe = vd.sync_count - 1
            rec = [r for r in vd.records if r.k >= k_safe]
            assert rec and np.all(rec[0].applied == 0.0)
            vd.resume_heartbeat(joint)
            keep_running(10)                        # heartbeats come back (safe, zero torque)
            rearm()
        out['heartbeat'] = {'trials': args.hb_trials,
                            'cycles_timeout_expiry_to_zero_torque': fig(hb_cycles),
                            'ms_since_last_heartbeat_at_detection': fig(hb_ms)}
        out['counters'] = dict(br.counters)

    qp = run_plant(n)
    ref = np.array([ref_at(k)[0] for k in range(n)])
    out['cycle'] = {
        'ticks': n, 'period_ms': cyc['period'], 'jitter_ms': cyc['jitter'],
        'latency_ms': cyc['latency'], 'tick_ms': cyc['tick'],
        'missed_responses': cycle_counters['missed_responses'],
        'overruns': cycle_counters['overruns'], 'safe_entries': cycle_counters['safe_entries'],
        'reasons': cycle_reasons,
        'rms_error_bridge_mrad': (np.sqrt(np.mean((ref - qb) ** 2, axis=0)) * 1e3).tolist(),
        'rms_error_plant_mrad': (np.sqrt(np.mean((ref - qp) ** 2, axis=0)) * 1e3).tolist(),
        'max_dev_vs_plant_mrad': (np.max(np.abs(qb - qp), axis=0) * 1e3).tolist(),
    }

    c = out['cycle']
    print(f'load average before: {out["config"]["loadavg_before"]}, {os.cpu_count()} CPUs')
    print(f'bridge start (SDO bring-up of 2 drives): {out["start_ms"]:.1f} ms')
    print(f'{c["ticks"]} ticks at {DT * 1e3:.0f} ms')
    for name in ('period_ms', 'jitter_ms', 'latency_ms', 'tick_ms'):
        f = c[name]
        print(f'  {name:11s} mean {f["mean"]:.3f}  std {f["std"]:.3f}  p50 {f["p50"]:.3f}  '
              f'p99 {f["p99"]:.3f}  max {f["max"]:.3f}  (ms)')
    print(f'  missed answers {c["missed_responses"]}, overruns {c["overruns"]}, '
          f'safe entries {c["safe_entries"]} {c["reasons"]}')
    print(f'  RMS error bridge {np.round(c["rms_error_bridge_mrad"], 3)} mrad, plant '
          f'{np.round(c["rms_error_plant_mrad"], 3)} mrad, max |q_bridge - q_plant| '
          f'{np.round(c["max_dev_vs_plant_mrad"], 3)} mrad')
    e = out['emcy']
    f = e['cycles_fault_to_zero_torque_all_drives']
    g = e['ms_fault_to_bridge_safe']
    print(f'EMCY faults: {e["trials"]} trials, cycles to zero torque at all drives: max '
          f'{f["max"]:.0f}, histogram {e["histogram_cycles"]}; fault -> bridge safe: mean '
          f'{g["mean"]:.2f} ms, max {g["max"]:.2f} ms')
    h = out['heartbeat']['cycles_timeout_expiry_to_zero_torque']
    print(f'heartbeat loss: {out["heartbeat"]["trials"]} trials, cycles from timeout expiry '
          f'to zero torque: mean {h["mean"]:.2f}, max {h["max"]:.2f}')
    if args.cost_ticks > 0:
        cost = {b: tick_cost(b, args.cost_ticks) for b in ('loopback', 'virtual')}
        out['tick_cost_us'] = {b: {'cpu': c, 'wall': w} for b, (c, w) in cost.items()}
        (lc, lw), (vc, vw) = cost['loopback'], cost['virtual']
        print(f'per tick, {args.cost_ticks} ticks on a manual clock (Bridge.tick + the '
              f'drives\' SYNC): loopback {lc:.0f} us CPU ({lw:.0f} us wall), python-can '
              f'virtual {vc:.0f} us CPU ({vw:.0f} us wall): loopback / virtual {lc / vc:.2f}x')
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
