"""Configuration of a session: one schema for the batch loop and every node.

Every setting lives in a *section* (``session``, ``model``, ``subject``, ``plant``,
``scenario``, ``controller``, ``gains``, ``pso``, ``shtessel``); a node declares the sections
it uses as ROS parameters named ``section.key`` (e.g. ``pso.particles``), with the
descriptions, ranges and read-only flags of :data:`SCHEMA`. The YAML files in ``config/`` are
ordinary ROS 2 parameter files keyed by node name (``/**`` for what every node shares), so
``--ros-args --params-file config/ulel.yaml`` loads them into a node, and
:func:`ulel_session.factory.load_config` merges the same files for ``ulel-batch``. Later
files override earlier ones; ``--set section.key=value`` overrides last.

This module is the schema and its checks of single values (types, ranges, choices,
run-time rules, node options); the typed builders of the core objects and the
cross-field check that builds each of them once (:func:`~ulel_session.factory.validate`)
live next to the factories, in :mod:`ulel_session.factory`. It imports no rclpy.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from ulel_control.st_smc import ShtesselParams
from ulel_pso.pso import PSOConfig
from ulel_sim.model import ModelParams
from ulel_sim.scenarios import SCENARIOS

from . import nominal as _nominal


@dataclass(frozen=True)
class Setting:
    """One parameter: default, description, bounds and whether it is fixed at start."""

    default: Any
    description: str
    lo: float | None = None
    hi: float | None = None
    read_only: bool = False
    choices: tuple | None = None


S = Setting
_INF = float('inf')

#: range of each PSO field (the swarm size and iterations are also bounded by the time
#: budget, :data:`PSO_BUDGET_FRACTION`; the node measures the cost of an evaluation)
PSO_RANGES = {'particles': (1, 1000), 'iterations': (0, 1000), 'c1': (0.0, 10.0),
              'c2': (0.0, 10.0), 'c3': (0.0, 1.0), 'w_min': (0.0, 2.0), 'w_max': (0.0, 2.0),
              'v_floor': (1e-12, 1.0), 'v_max': (1e-9, 10.0), 'search_box': (1e-9, 10.0),
              'alpha': (0.0, 1e6), 'beta': (0.0, 1e6), 'gamma': (0.0, 1e6),
              'horizon': (1e-4, 1.0), 'smoothness': (0.0, 1e6)}

#: range of each Shtessel-Taleb-Plestan field (all > 0: ShtesselParams refuses 0): rates
#: (1/s) and gains (rad/s^2) within a few orders of the defaults; alpha_max within the
#: gain bounds' scale (k1_max <= 1e4), mu (rad/s) a boundary layer, epsilon a ratio
SHTESSEL_RANGES = {'omega1': (1e-6, 1e4), 'gamma1': (1e-6, 1e4), 'mu': (1e-9, 1.0),
                   'alpha_m': (1e-6, 1e4), 'eta': (1e-6, 1e4), 'epsilon': (1e-6, 10.0),
                   'alpha_max': (1e-6, 1e4)}

def _fourier_settings() -> dict:
    """``scenario.fourier.*``: the excitation's Fourier series (``ulel_sim.scenarios.Fourier``)."""
    from ulel_sim.scenarios import Fourier
    f = Fourier()
    out = {'fourier.period': S(f.period, 'excitation: base period of the Fourier series (s)',
                               0.1, 3600.0),
           'fourier.ramp_time': S(f.ramp_time, 'excitation: minimum-jerk fade-in (s)', 0.0,
                                  3600.0),
           'fourier.offset': S(list(f.offset), 'excitation: centre per joint (rad)', -math.pi,
                               math.pi)}
    for kind in ('sin', 'cos'):
        for j, joint in enumerate(('shoulder', 'elbow')):
            out[f'fourier.{kind}_{joint}'] = S(
                list(getattr(f, kind)[j]), f'excitation: {kind}(l w t) coefficients of the '
                f'{joint}, l = 1..L (rad)', -math.pi, math.pi)
    return out


#: section -> key -> Setting. Types follow the defaults (float, int, str, bool, list).
SCHEMA: dict[str, dict[str, Setting]] = {
    'session': {
        'dt': S(0.004, 'sample time (s); 250 Hz as on the paper\'s dSpace target', 1e-4, 0.1,
                True),
        'duration': S(100.0, 'simulated session length (s)', 0.0, 36000.0),
        'seed': S(0, 'seed of every random generator of the session', 0, 2**31 - 1),
        'realtime': S(False, 'true: wall-clock 250 Hz ticks; false: lockstep sim time',
                      read_only=True),
    },
    'model': {f: S(getattr(ModelParams(), f),
                   f'exoskeleton model parameter {f} (Appendix A.2; SI units)',
                   0.0 if f not in ('y_m1', 'y_m2', 'x_m1', 'x_m2') else -1.0,
                   1e3, True)
              for f in ModelParams.__dataclass_fields__},
    'subject': {
        'profile': S('none', 'wearer profile name (reports only)'),
        'present': S(False, 'whether a wearer is strapped in', read_only=True),
        'mass_kg': S(70.0, 'wearer body mass (kg)', 10.0, 250.0, True),
        'height_m': S(1.75, 'wearer height (m)', 1.0, 2.3, True),
    },
    'plant': {
        'substeps': S(8, 'RK4 substeps per sample', 1, 1000, True),
        'torque_limit': S([40.0, 20.0], 'last-line motor torque limit per joint (N m)', 0.0,
                          1e3),
        'encoder_counts': S(0, 'encoder counts per joint revolution (0: exact position)', 0,
                            10**9, True),
        'velocity_noise_std': S(0.0, 'measured velocity noise std (rad/s)', 0.0, 10.0, True),
        'q0': S([], 'initial position (rad); empty: the reference at t = 0', -math.pi,
                math.pi, True),
    },
    'scenario': {
        'name': S('paper', 'exercise', choices=tuple(SCENARIOS)),
        'reference': S('', 'override the reference kind (paper|reaching|multisine)'),
        'disturbance': S('', 'override the disturbance profile (paper|none)'),
        'disturbance_kind': S('', "override the disturbance unit: 'acceleration' (rad/s^2) "
                                  "or 'torque' (N m)"),
        'disturbance_amplitude': S([5.0, 2.0], 'Eq. 15 amplitudes per joint', -1e3, 1e3),
        # the excitation scenario's Fourier series (config/scenario_excitation.yaml)
        **_fourier_settings(),
    },
    'controller': {
        'mode': S('classic', 'gain policy', choices=('classic', 'adaptive', 'shtessel'),
                  read_only=True),
        'lambda': S(5.0, 'sliding-surface slope lambda (1/s); Table IV unknown: our choice',
                    1e-3, 1e3),
        'torque_limit': S([40.0, 20.0], 'controller-side torque saturation (N m)', 0.0, 1e3),
        'z_max': S(200.0, 'anti-windup bound of the integral term (rad/s^2)', 0.0, 1e6),
        'classic_gains': S([6.0, 4.0, 6.0, 4.0], 'K1_1, K1_2, K2_1, K2_2 of the classic '
                                                 'controller (paper: diag(6, 4) each)', 0.0,
                           1e4),
        'initial_gains': S('good', "adaptive start: 'good' (K1 ~ U[1,5], K2 ~ U[1,3], as "
                                   "the paper), 'bad', or 'K1_1,K1_2,K2_1,K2_2'"),
        'bad_gains': S([25.0, 20.0, 30.0, 20.0], "the 'bad' start K' (our choice)", 0.0,
                       1e4),
        'nominal_subject': S(False, 'include the wearer in the nominal model', read_only=True),
    },
    'gains': {
        'delta': S([2.5, 1.4], 'bound of |d\'| per joint used in K2 > delta', 0.0, 1e4),
        'margin': S(0.05, 'relative margin inside K2 > delta and K1^2 > 4 K2', 0.0, 0.99),
        'k1_min': S([0.5, 0.5], 'lowest K1 per joint', 0.0, 1e4),
        'k1_max': S([40.0, 30.0], 'highest K1 per joint', 0.0, 1e4),
        'k2_max': S([60.0, 40.0], 'highest K2 per joint', 0.0, 1e4),
        'rate_limit': S([0.2, 0.2, 0.2, 0.2], 'largest gain change per sample', 0.0,
                        1e4),
        'delay_rate_scale': S(1.0, 'rate_limit (and the swarm box) x (1 + this x command '
                              'delay in samples); 0: the same at every delay', 0.0, 10.0),
    },
    'pso': {f: S(getattr(PSOConfig(), f) if not isinstance(getattr(PSOConfig(), f), tuple)
                 else list(getattr(PSOConfig(), f)),
                 f'online PSO setting {f} (Table IV unknown: our choice, see config/ulel.yaml)',
                 *PSO_RANGES.get(f, (None, None)))
            for f in PSOConfig.__dataclass_fields__},
    'shtessel': {f: S(getattr(ShtesselParams(), f), f'Shtessel-Taleb-Plestan {f}',
                      *SHTESSEL_RANGES[f])
                 for f in ShtesselParams.__dataclass_fields__},
    # Range of motion. The paper's Table III (field of motion of ULEL) is an image we do not
    # have: these defaults are OUR CONSERVATIVE CHOICE, inside the human range of motion and
    # well outside the paper's reference (0.21 .. 0.84 rad on both joints).
    'limits': {
        'q_min': S([-0.35, 0.0], 'hard lower joint limit per joint (rad); Table III unknown: '
                                 'conservative choice of ours', -math.pi, math.pi),
        'q_max': S([2.1, 2.1], 'hard upper joint limit per joint (rad); Table III unknown: '
                               'conservative choice of ours', -math.pi, math.pi),
        'soft_zone': S(0.1, 'width inside each hard limit where the controller stops pushing '
                            'outward beyond the gravity hold (rad)', 0.0, 1.0),
    },
}

# the nominal model of the controller and the PSO (ulel_session/nominal.py)
SCHEMA['model']['source'] = S(
    'physical', "nominal model of the controller and the PSO: 'physical' (the model section, "
                "with the wearer if controller.nominal_subject) or 'identified' (the "
                "identified section that ulel-identify writes)", read_only=True,
    choices=_nominal.SOURCES)
SCHEMA['identified'] = {k: S(list(d) if isinstance(d, list) else d, desc, read_only=True)
                        for k, (d, desc) in _nominal.IDENTIFIED_KEYS.items()}

SCHEMA['controller']['profile'] = S(
    '', "name of the controller profile (config/controller_<profile>.yaml) this config came "
        "from; names the session's group in sweeps and reports ('' = the mode)",
    read_only=True)

# the law variant (discretisation of the K1 term, the PSO's prediction) and plant realism:
# the paper's explicit law flips sign sample to sample; the variants are measured against it
SCHEMA['controller']['discretization'] = S(
    'explicit', "K1 term of Eq. 4: 'explicit' (paper) or 'semi_implicit' (evaluated at the S "
                "it produces; no sample-to-sample sign flip)", choices=('explicit',
                                                                         'semi_implicit'),
    read_only=True)
SCHEMA['pso']['prediction'] = S(
    'nominal', "q'' of the PSO prediction: 'nominal' (Eq. 11-12 as printed) or "
               "'disturbance_aware' (M^-1 (u - H) - z_prev)",
    choices=('nominal', 'disturbance_aware'), read_only=True)
# the controller's prediction over the command delay (ulel_control.predictor)
SCHEMA['controller'].update({
    'delay_samples': S(-1, "samples the law predicts ahead (0, 1, 2): the plant side's command "
                           "delay; -1 = take it from the plant side (plant.command_delay_samples"
                           ", the bridge's SYNC: 1; a node started on its own: the delay the "
                           "plant side declares on /session/ready)", -1, 2, True),
    'observer_gain': S(1.0, 'gain L of the residual-acceleration observer of the prediction '
                            '(1: the residual of one sample, lower: filtered)', 1e-3, 1.0, True),
    'disturbance_estimate': S('observer', "disturbance in the prediction: 'observer' "
                                          "(residual acceleration) or 'integral' (-z)",
                              choices=('observer', 'integral'), read_only=True),
    'follow_delay': S(True, "measure the plant's command delay from its echo of the applied "
                            "torque (/joint_states effort) and predict over the delay found "
                            "(ERROR in /diagnostics when it is not the assumed one)",
                      read_only=True),
})
SCHEMA['plant'].update({
    'command_delay_samples': S(0, 'samples (0, 1 or 2) before a command is applied (CANopen: '
                                  'one SYNC)', 0, 2, True),
    'model_error.mass': S(0.0, 'plant link masses off the nominal model by this fraction',
                          -0.9, 10.0, True),
    'model_error.inertia': S(0.0, 'plant link inertias off the nominal model by this '
                                  'fraction', -0.9, 10.0, True),
})

# ---------------------------------------------------------------------------- run-time rules
# "Limits only tighten at run time": once a node runs, each of these may only move in the
# safer direction (elementwise for lists; the length stays): 'down' = only lower, 'up' =
# only higher, 'fixed' = read-only. Node-local options (plant side) are ruled here too.
RUNTIME_RULES: dict[str, tuple[str, str]] = {
    'plant.torque_limit': ('down', 'less torque at the motors'),
    'controller.torque_limit': ('down', 'less commanded torque'),
    'controller.z_max': ('down', 'less authority of the integral term'),
    'gains.k1_max': ('down', 'a lower ceiling of K1'),
    'gains.k2_max': ('down', 'a lower ceiling of K2'),
    'gains.rate_limit': ('down', 'slower gain changes'),
    'gains.delay_rate_scale': ('down', 'slower gain changes under a command delay'),
    'gains.k1_min': ('up', 'farther inside the proven-stable set'),
    'gains.delta': ('up', 'farther inside the proven-stable set (K2 > delta)'),
    'gains.margin': ('up', 'farther inside the proven-stable set'),
    'limits.q_min': ('up', 'a narrower range of motion'),
    'limits.q_max': ('down', 'a narrower range of motion'),
    'limits.soft_zone': ('up', 'the controller stops pushing outward earlier'),
    'watchdog_periods': ('down', 'the safe state comes sooner after a lost controller'),
    'watchdog_hold_periods': ('down', 'a late command is held for fewer periods'),
    'safe_damping': ('up', 'more braking in the safe state (passive, within torque_limit)'),
    'session.dt': ('fixed', 'the sample time of a running session'),
    'session.realtime': ('fixed', 'the timing mode of a running session'),
    'controller.mode': ('fixed', 'the gain policy of a running session'),
}

#: discrete stability of the sliding surface: on S = 0 the error obeys e' = -lambda e, whose
#: sampled form e_{k+1} = (1 - lambda dt) e_k is stable for lambda dt < 2 and without sign
#: alternation for lambda dt < 1; we keep lambda dt <= 0.5 (at most halving per sample),
#: i.e. lambda <= 125 1/s at 250 Hz
LAMBDA_DT_MAX = 0.5

#: the online search (particles x (iterations + 1) cost evaluations) must fit in this
#: fraction of dt (measured per evaluation by the gain server; the rest of the sample is the
#: controller's, the plant's and the transport's)
PSO_BUDGET_FRACTION = 0.5


def runtime_violation(name: str, old, new) -> str | None:
    """None when ``name`` may change from ``old`` to ``new`` on a running node (its
    :data:`RUNTIME_RULES` entry, none: free), else the refusal naming it and why."""
    rule = RUNTIME_RULES.get(name)
    if rule is None:
        return None
    direction, why = rule
    if direction == 'fixed':
        return None if new == old else f'{name}: read-only while a session runs ({why})'
    lo, ln = isinstance(old, (list, tuple)), isinstance(new, (list, tuple))
    if lo != ln or (lo and len(old) != len(new)):
        return f'{name}: keeps its length while a session runs (was {old!r})'
    pairs = list(zip(old, new)) if lo else [(old, new)]
    for i, (a, b) in enumerate(pairs):
        if (direction == 'down' and b > a) or (direction == 'up' and b < a):
            el = f'[{i}] ' if lo else ''
            verb = 'lowered' if direction == 'down' else 'raised'
            return (f'{name}: may only be {verb} while a session runs (safer: {why}); '
                    f'{el}{a!r} -> {b!r} refused')
    return None


#: which node declares which sections
NODE_SECTIONS = {
    'plant_sim': ('session', 'model', 'subject', 'plant', 'limits'),
    'reference_generator': ('session', 'scenario'),
    'st_smc_controller': ('session', 'model', 'subject', 'controller', 'gains', 'shtessel',
                          'limits', 'identified'),
    'pso_gain_server': ('session', 'model', 'subject', 'controller', 'gains', 'pso',
                        'identified'),
    'session_recorder': ('session',),
}


# ---------------------------------------------------------------------------- node options
# Options of one node that are not settings of the session (watchdog, bridge, drives, CAN,
# real time, recorder, live view): declared by the node with ``NodeConfig.local(name)`` from
# these Settings (description, range, choices, read-only), checked by :func:`load_config`
# (``session_prep``, ``ulel-batch``) in parameter files and ``--set`` like the sections above.
# Their names are the parameter names (no section prefix added); the real-time options of
# every node are the ``rt`` group: rt.priority, rt.cpus, rt.lock_memory, rt.gc, rt.lockstep,
# rt.thread.

def _rt(priority: int, lo: int = 0) -> dict[str, Setting]:
    return {
        'rt.priority': S(priority, 'real time: SCHED_FIFO priority of the executor (or tick) '
                                   'thread (0: normal scheduling; a warning and a diagnostics '
                                   'entry when the OS refuses)', lo, 99, True),
        'rt.cpus': S('', "real time: CPU affinity of the executor thread, e.g. '1' or '0,2-3' "
                         "(empty: any CPU)", read_only=True),
        'rt.lock_memory': S(True, 'real time: mlockall(MCL_CURRENT | MCL_FUTURE) at start',
                            read_only=True),
        'rt.gc': S('between', 'real time: garbage collection; between = gc.freeze after '
                              'start-up and a young collection after each step',
                   read_only=True, choices=('between', 'disabled', 'default')),
        'rt.lockstep': S(False, 'lockstep too: SCHED_FIFO rt.priority for the executor '
                                'thread and the middleware\'s threads just below it (not '
                                'rt.cpus, rt.lock_memory or rt.gc): the step\'s wake-ups then '
                                'never wait behind the recorder or other normal-priority load; '
                                'a lockstep node only waits for the others, it never spins. '
                                'Off by default: a composed lockstep process died once of a '
                                'SIGSEGV in the EventsExecutor\'s spin with it on',
                         read_only=True),
    }


_GRAPH_OPTIONS = {
    'expect_recorder': S(False, 'start barrier: every data writer also waits for one recorder '
                                'subscription (session_recorder)', read_only=True),
    'diagnostics_period': S(0.5, 'wall period of /diagnostics (s)', 0.01, 60.0, True),
    'exit_on_done': S(False, 'finish (exit 0) once /session/done says the session is over and '
                             'this node did its part; false: keep running until stopped',
                      read_only=True),
    'publish_timeout': S(30.0, 'lockstep: a data publish that a slow reliable reader keeps '
                               'blocked (full keep-all history) waits for it this long at '
                               'most (the session is paced), then the session ends (exit 3, '
                               'with the reason)', 0.1, 1e6, True),
}
_PLANT_OPTIONS = {
    'watchdog_periods': S(12, 'real time: the controller is lost (safe state) when the newest '
                              '/torque_command is this many samples old', 1, 10000),
    'participants': S(['reference_generator', 'st_smc_controller'],
                      'nodes whose /session/ready the plant side waits for (plus the ones '
                      'they need)', read_only=True),
    'start_timeout': S(60.0, 'exit 2 when the start barrier does not hold after this many s '
                             '(0: wait forever)', 0.0, 1e6, True),
    'safe_damping': S(0.0, 'safe state torque -safe_damping * q_dot (N m s/rad); 0: zero '
                           'torque', 0.0, 1e3),
    'watchdog_hold_periods': S(3, 'real time: a command late by up to this many samples is '
                                  'held; after it the torque ramps to the safe torque until '
                                  'watchdog_periods', 0, 10000),
    'grace_cycles': S(25, 'real time: samples after the start without deadline misses or '
                          'watchdog trips (bring-up settles)', 0, 100000, True),
    'writer_policy': S('go_safe', 'a refused second/unknown writer on /torque_command, '
                                  '/disturbance, /reference: go_safe (latched safe state '
                                  'until ~/rearm) or refuse_only', read_only=True,
                       choices=('go_safe', 'refuse_only')),
    'recovery': S(True, 're-arm beyond a joint limit enters recovery (only torque back '
                        'inside); false: refused', read_only=True),
    'record_file': S('', "the plant side's own record of every sample it applied (state, "
                         'command held, torque applied, mode; ulel_sim.plant_record), '
                         'written in blocks while the session runs (empty: none)',
                     read_only=True),
    'rt.rephase_late': S(0.25, 'real time, executor timer: a tick that starts later than '
                               '(1 + this) periods after the one before restarts the period '
                               'from itself, so the state it publishes keeps a whole period '
                               'for its command (else the next tick came that much early and '
                               'its command missed it); 0: the fixed grid', 0.0, 100.0,
                         True),
    'rt.thread': S(False, 'real time: tick on a dedicated thread at SCHED_FIFO rt.priority '
                          '(absolute deadlines, mlockall, gc frozen and collected between '
                          'ticks) instead of the executor timer', read_only=True),
    **_rt(50, 1),
}
# BridgeConfig (ulel_sim/hardware/bridge.py) fields as bridge.<key>; test_params checks the
# defaults against the dataclass
_BRIDGE_OPTIONS = {f'bridge.{k}': S(v, f'bridge: {d} (ulel_sim.hardware.bridge.BridgeConfig)',
                                    lo, hi, True, ch)
                   for k, v, d, lo, hi, ch in (
    ('torque_mode', 'cst', "drive torque target: 'cst' (0x6071 per mille) or 'current' (mA)",
     None, None, ('cst', 'current')),
    ('safe_action', 'quick_stop', 'controlword of the safe state', None, None,
     ('quick_stop', 'disable_voltage')),
    ('immediate_stop', True, 'an e-stop or a latched fault also writes the safe controlword '
                             'to every drive at once (expedited SDO download of 0x6040), not '
                             'only with the next SYNC', None, None, None),
    ('response_timeout', 0.003, 's after SYNC for every TPDO (< the period)', 1e-5, 1.0, None),
    ('max_missed_responses', 3, 'consecutive missing answers before the safe state', 1, 1000,
     None),
    ('overrun_periods', 20.0, 'a cycle later than this many periods is a loss: safe state, '
                              'latched (80 ms: the drives\' consumer heartbeat timeout less '
                              'the bridge heartbeat period)', 1.0, 1000.0, None),
    ('gap_periods', 1.5, 'a cycle later than this many periods is a gap: ridden through, '
                         'counted (the drives hold the last target)', 1.0, 1000.0, None),
    ('burst_late_periods', 25.0, 'stale time (periods, summed over the gaps of the last '
                                 'burst_window cycles) beyond which the bridge limps: zero '
                                 'torque, drives enabled, not latched', 0.0, 1e6, None),
    ('burst_window', 250, 'cycles of the burst window', 1, 1_000_000, None),
    ('recover_cycles', 25, 'consecutive on-time cycles that end a limp', 1, 1_000_000, None),
    ('heartbeat_period_ms', 10, 'producer heartbeat written to each drive (0x1017, ms)', 0,
     65535, None),
    ('heartbeat_timeout', 0.1, 's without a drive heartbeat: safe state (more than an allowed '
                               'overrun plus a heartbeat period)', 1e-3, 60.0, None),
    ('master_node_id', 127, "CANopen id of the bridge's own heartbeat", 1, 127, None),
    ('master_heartbeat_ms', 20, 'bridge heartbeat period (ms)', 0, 65535, None),
    ('drive_consumer_timeout_ms', 100, 'drives fault without the bridge heartbeat (0x1016, '
                                       'ms; 0: off)', 0, 65535, None),
    ('check_rated_torque', True, "refuse a drive whose 0x6076 differs", None, None, None),
    ('sdo_timeout', 0.5, 's per SDO transfer during bring-up', 1e-3, 60.0, None),
    ('bringup_timeout', 2.0, 's for each drive to reach a state', 1e-3, 600.0, None),
    ('rearm_timeout_cycles', 250, 'ticks for a re-arm to succeed', 1, 100000, None),
    ('grace_cycles', 25, 'first cycles after start without the overrun check', 0, 100000,
     None),
    ('clear_faults_on_start', False, 'reset drive faults at bring-up (else a faulted drive '
                                     'stops the start)', None, None, None),
    ('eds_path', '', 'EDS of the real drives (empty: the built-in EPOS-like dictionary)',
     None, None, None))}
_BRIDGE_OPTIONS.update({
    'virtual_drives': S(False, 'run simulated drives (the plant model) on a virtual CAN bus '
                               'in this process', read_only=True),
    'gc_freeze': S(True, 'after bring-up, move every object to the permanent GC generation',
                   read_only=True),
    'bus_error_limit': S(25, 'exit 5 after this many consecutive cycles with CAN errors', 1,
                         100000, True),
    'virtual.sample': S('at_sync', 'virtual drives: when TPDO actuals are sampled (at_sync: as '
                                   'real drives; after_step: no transport delay)',
                        read_only=True, choices=('at_sync', 'after_step')),
    'virtual.bus': S('loopback', 'virtual drives: in-process CAN bus (loopback: frames '
                                 'handled in the sending thread, no bus threads; virtual: '
                                 "python-can's threaded virtual bus, a notifier thread on "
                                 'each side as on a real bus)',
                     read_only=True, choices=('loopback', 'virtual')),
    'virtual.rpdo_timeout_syncs': S(0, 'virtual drives: fault after this many SYNCs without '
                                       'RPDO (0: off)', 0, 100000, True),
    'can.interface': S('socketcan', 'python-can interface of the bus', read_only=True),
    'can.channel': S('can0', 'python-can channel of the bus', read_only=True),
    'can.bitrate': S(1_000_000, 'bit rate (bit/s)', 10_000, 1_000_000, True),
    'rig_file': S('', 'rig file (config/rig_<name>.yaml: drives, identity, scaling, limits, '
                      'homing; ulel_sim.hardware.rigfile); empty: the drives.* parameters',
                  read_only=True),
    'autostart': S(False, 'configure and activate at once (no lifecycle manager; else the '
                          'node waits unconfigured for `ros2 lifecycle set`)', read_only=True),
    'bridge.require_homed': S(True, 'refuse to activate torque on a joint whose drive is not '
                                    'homed (statusword bit 15)', read_only=True),
})
# DriveUnits (ulel_sim/hardware/units.py) per joint as drives.<joint>.<key>
_UNIT_FIELDS = (   # key, description, lo, hi
    ('encoder_counts_per_rev', 'counts per motor revolution (quadrature)', 1, 2**31 - 1),
    ('gear_ratio', 'motor revolutions per joint revolution', 1e-3, 1e5),
    ('gear_efficiency', 'gear efficiency, (0, 1]', 1e-3, 1.0),
    ('torque_constant', 'N m / A', 1e-6, 100.0),
    ('rated_torque', 'N m at the motor shaft (0x6076)', 1e-6, 1e4),
    ('rated_torque_unit', 'N m per LSB of 0x6076 (CiA 402: mN m)', 1e-9, 1.0),
    ('current_limit', 'A, drive output current limit', 1e-3, 1e3),
    ('direction', '+1, or -1 if the motor turns against the joint', -1, 1),
    ('position_offset', 'counts at q = 0 (homing), INT32', -(2**31), 2**31 - 1),
    ('velocity_unit', "unit of 0x606C: 'rpm' or 'counts_per_s'", None, None),
    ('velocity_scale', 'value of one LSB of 0x606C in velocity_unit', 1e-12, 1e6),
)
_UNIT_DEFAULTS = {'shoulder': (1, dict(encoder_counts_per_rev=4096, gear_ratio=160.0,
                                       gear_efficiency=0.75, torque_constant=0.0603,
                                       rated_torque=0.177, rated_torque_unit=1e-3,
                                       current_limit=10.0, direction=1, position_offset=0,
                                       velocity_unit='rpm', velocity_scale=1.0)),
                  'elbow': (2, dict(encoder_counts_per_rev=4096, gear_ratio=100.0,
                                    gear_efficiency=0.75, torque_constant=0.0538,
                                    rated_torque=0.0883, rated_torque_unit=1e-3,
                                    current_limit=5.0, direction=1, position_offset=0,
                                    velocity_unit='rpm', velocity_scale=1.0))}
for _j, (_nid, _vals) in _UNIT_DEFAULTS.items():
    _BRIDGE_OPTIONS[f'drives.{_j}.node_id'] = S(_nid, f'CANopen node id of the {_j} drive', 1,
                                                127, True)
    for _k, _d, _lo, _hi in _UNIT_FIELDS:
        _BRIDGE_OPTIONS[f'drives.{_j}.{_k}'] = S(
            _vals[_k], f'{_j} drive scaling: {_d}', _lo, _hi, True,
            ('rpm', 'counts_per_s') if _k == 'velocity_unit' else None)

_RECORDER_OPTIONS = {
    'output_dir': S('session_bag', 'bag directory (must not hold a bag)', read_only=True),
    'bag_name': S('session', 'file stem: <bag_name>_<i>.mcap', read_only=True),
    'compression': S('zstd', 'chunk compression', read_only=True,
                     choices=('zstd', 'lz4', 'none')),
    'topics': S([''], 'topics to record (empty: every graph topic)', read_only=True),
    'topics_regex': S('', 'also record graph topics matching this regex', read_only=True),
    'split_duration_s': S(0.0, 'new file after this many s (0: never)', 0.0, 1e7, True),
    'split_size_bytes': S(0, 'new file at this size (0: never)', 0, 2**62, True),
    'session_info': S('', 'session info JSON stored in custom_data', read_only=True),
    'log_time': S('auto', "log time: 'sim' (sample time, lockstep), 'receive' (wall clock) or "
                          "'auto' (sim unless the session info says realtime)",
                  read_only=True, choices=('auto', 'sim', 'receive')),
    'poll_s': S(0.02, 'main(): take every subscription this often (s)', 1e-4, 10.0, True),
    'drain_timeout_s': S(10.0, 'after /session/done: close once no sample came for this '
                               'long, complete or not (s)', 0.0, 3600.0),
    'quiet_s': S(0.2, 'topics quiet this long = drained (s)', 0.0, 60.0),
    'exit_on_done': S(True, 'close and exit when the session is done'),
    'rt.priority': S(5, 'SCHED_FIFO priority of the polling thread and (real time) the '
                        'middleware threads, below every thread of the loop, above '
                        'normal-priority load (0: normal scheduling; a warning when the OS '
                        'refuses)', 0, 99, True),
    'rt.lockstep_receive_priority': S(0, 'lockstep: SCHED_FIFO priority of the middleware '
                                         'threads that receive the samples (the polling '
                                         'thread then at rt.priority); with the nodes at '
                                         'rt.lockstep, 60 puts them above every node (their '
                                         'rt.priority, 30-50 by default), so no datagram is '
                                         'dropped at a full socket (0: normal scheduling in '
                                         'lockstep, niced by the launcher)',
                                      0, 99, True),
}
_LIVE_OPTIONS = {
    'port': S(8765, 'WebSocket port (0: any free port)', 0, 65535, True),
    'host': S('127.0.0.1', 'address to listen on (0.0.0.0: every interface)', read_only=True),
    'poll_s': S(0.02, 'forward what arrived this often (s)', 0.001, 1.0, True),
    'depth': S(256, 'per-topic queue of the data readers (rate_hz 0)', 1, 100000, True),
    'rate_hz': S(50.0, 'forward at most this many samples per second and data topic, the '
                       'newest (0: every sample)', 0.0, 10000.0, True),
    'linger_s': S(1.0, 'keep serving this long after /session/done', 0.0, 3600.0, True),
    'exit_on_done': S(True, 'exit after /session/done', read_only=True),
    'topics': S(['/joint_states', '/controller_state', '/pso/status'],
                "data topics to serve (['*']: every graph topic); the non-data topics "
                "(diagnostics, e-stop, session) are always served", read_only=True),
    'wait_ready': S(True, 'subscribe to a data topic only once every node writing it said '
                          'ready on /session/ready (the start barrier counts readers)',
                    read_only=True),
}

_LOCKSTEP_TIMEOUT = S(10.0, 'lockstep: exit 3 when one step waits longer than this many s',
                     0.01, 1e6, True)

#: node name -> parameter name -> Setting: every node-local option of every node
NODE_OPTIONS: dict[str, dict[str, Setting]] = {
    'plant_sim': {**_GRAPH_OPTIONS, **_PLANT_OPTIONS, 'lockstep_timeout': _LOCKSTEP_TIMEOUT},
    'hardware_bridge': {**_GRAPH_OPTIONS, **_PLANT_OPTIONS, **_BRIDGE_OPTIONS,
                        'lockstep_timeout': _LOCKSTEP_TIMEOUT},
    'reference_generator': {**_GRAPH_OPTIONS, **_rt(40),
                            'reference_lead': S(100, 'steps published ahead of the plant', 0,
                                                1_000_000, True)},
    'st_smc_controller': {**_GRAPH_OPTIONS, **_rt(45),
                          'reference_stale_periods': S(3, 'real time: use an older /reference '
                                                          'for at most this many periods', 0,
                                                       10000)},
    'pso_gain_server': {**_GRAPH_OPTIONS, **_rt(30)},
    'session_recorder': _RECORDER_OPTIONS,
    'live_view': _LIVE_OPTIONS,
}


def option_names() -> set[str]:
    """Every node option name (of any node)."""
    return {n for opts in NODE_OPTIONS.values() for n in opts}


def check_option(name: str, value, node: str | None = None, where: str = ''):
    """``value`` of node option ``name`` checked (type, range, choices) against the Setting
    of ``node`` (None: of every node that declares it); returns it as the option's type.
    Raises :class:`ConfigError` naming the option."""
    nodes = [node] if node is not None else [n for n, o in NODE_OPTIONS.items() if name in o]
    if not nodes or any(name not in NODE_OPTIONS.get(n, {}) for n in nodes):
        raise ConfigError(f'{where}{name}: not an option of {node or "any node"}')
    out = value
    for n in nodes:
        s = NODE_OPTIONS[n][name]
        out = _check_setting(name, s, value, where)
    return out


def config_dir() -> Path:
    """The ``config/`` folder: the source tree's, else the installed ``share/ulel/config``."""
    here = Path(__file__).resolve().parent.parent / 'config'
    if here.is_dir():
        return here
    import sys
    for prefix in [sys.prefix] + os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        cand = Path(prefix) / 'share' / 'ulel' / 'config'
        if cand.is_dir():
            return cand
    raise FileNotFoundError('ulel config/ directory not found (source tree or share/ulel)')


class ConfigError(ValueError):
    """A bad setting; the message names the key (and the file) and says why."""


def defaults() -> dict[str, dict[str, Any]]:
    return {sec: {k: (list(s.default) if isinstance(s.default, list) else s.default)
                  for k, s in keys.items()} for sec, keys in SCHEMA.items()}


def _check_value(sec: str, key: str, value: Any, where: str) -> Any:
    return _check_setting(f'{sec}.{key}', SCHEMA[sec][key], value, where)


def _check_setting(name: str, s: Setting, value: Any, where: str) -> Any:
    d = s.default
    if isinstance(d, bool):
        if not isinstance(value, bool):
            raise ConfigError(f'{where}{name}: expected true or false, got {value!r}')
        return value
    if isinstance(d, str):
        if not isinstance(value, str):
            raise ConfigError(f'{where}{name}: expected a string, got {value!r}')
        if s.choices and value not in s.choices:
            raise ConfigError(f'{where}{name}: {value!r} is not one of {", ".join(s.choices)}')
        return value
    if isinstance(d, list) and d and isinstance(d[0], str):
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f'{where}{name}: expected a list of strings, got {value!r}')
        return list(value)
    if isinstance(d, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f'{where}{name}: expected a list of numbers, got {value!r}')
        out = []
        for v in value:
            out.append(_check_number(name, v, s, where, float))
        return out
    typ = int if isinstance(d, int) else float
    return _check_number(name, value, s, where, typ)


def _check_number(name, v, s, where, typ):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f'{where}{name}: expected a number, got {v!r}')
    if typ is int and not float(v).is_integer():
        raise ConfigError(f'{where}{name}: expected an integer, got {v!r}')
    if not math.isfinite(float(v)):
        raise ConfigError(f'{where}{name}: must be finite, got {v!r}')
    if s.lo is not None and v < s.lo:
        raise ConfigError(f'{where}{name}: must be >= {s.lo:g}, got {v!r}')
    if s.hi is not None and v > s.hi:
        raise ConfigError(f'{where}{name}: must be <= {s.hi:g}, got {v!r}')
    return typ(v)


def merge_params(cfg: dict, params: dict, where: str = '') -> None:
    """Merge flat ``{'section.key': value}`` (or nested) settings into ``cfg``, checked."""
    for name, value in _flatten(params).items():
        if '.' not in name:
            raise ConfigError(f'{where}{name}: settings are section.key (sections: '
                              f'{", ".join(SCHEMA)}) or a node option (NODE_OPTIONS)')
        sec, key = name.split('.', 1)
        if sec not in SCHEMA:
            raise ConfigError(f'{where}{name}: unknown section {sec!r} (known: '
                              f'{", ".join(SCHEMA)})')
        if key not in SCHEMA[sec]:
            raise ConfigError(f'{where}{name}: unknown key {key!r} in section {sec!r} '
                              f'(known: {", ".join(SCHEMA[sec])})')
        cfg[sec][key] = _check_value(sec, key, value, where)


def _flatten(d: dict, prefix: str = '') -> dict:
    out = {}
    for k, v in d.items():
        name = f'{prefix}{k}'
        if isinstance(v, dict):
            out.update(_flatten(v, name + '.'))
        else:
            out[name] = v
    return out


WILDCARDS = ('/**', '**')


#: libyaml's parser when PyYAML has it (the same safe constructor and resolver as
#: ``yaml.safe_load``, about 10x less CPU: every CLI and node reads several config files)
_YAML_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)


def load_yaml(text: str):
    """``yaml.safe_load(text)``, with libyaml's parser when available."""
    return yaml.load(text, Loader=_YAML_LOADER)


def read_params_file(path: Path, split: bool = False):
    """Settings of a ROS 2 parameter file, all nodes' ``ros__parameters`` merged.

    With ``split``, returns ``(wildcard, node_specific)``: the ``/**`` entries and those of
    named nodes apart, because rcl gives a node's own key precedence over ``/**`` whatever
    the file order (:func:`load_config` follows that rule).
    """
    where = f'{path}: '
    try:
        data = load_yaml(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f'{path}: config file not found') from None
    except yaml.YAMLError as exc:
        raise ConfigError(f'{where}not valid YAML ({exc})') from None
    wild: dict = {}
    named: dict = {}
    if data is None:
        return (wild, named) if split else {}
    if not isinstance(data, dict):
        raise ConfigError(f'{where}expected a mapping of node names')
    for node, body in data.items():
        if not isinstance(body, dict) or 'ros__parameters' not in body:
            raise ConfigError(f'{where}{node}: expected a ros__parameters mapping')
        target = wild if str(node) in WILDCARDS else named
        for name, value in _flatten(body['ros__parameters'] or {}).items():
            if _is_option(name):
                continue                  # node options: read_node_options
            if name in target and target[name] != value:
                raise ConfigError(f'{where}{name}: given different values for two nodes')
            target[name] = value
    if split:
        return wild, named
    merged = dict(wild)
    merged.update(named)
    return merged


def _is_option(name: str) -> bool:
    sec = name.split('.', 1)[0]
    return (sec not in SCHEMA or '.' not in name) and name in option_names()


def read_node_options(path: Path) -> list[tuple[str, str, Any]]:
    """``(node, name, value)`` of every node option (:data:`NODE_OPTIONS`) in a parameter
    file (``node`` as written, e.g. ``/**``)."""
    data = load_yaml(Path(path).read_text()) or {}
    out = []
    for node, body in data.items():
        for name, value in _flatten(body.get('ros__parameters') or {}).items():
            if _is_option(name):
                out.append((str(node).lstrip('/'), name, value))
    return out


def check_node_options(entries, where: str = '') -> None:
    """Check ``(node, name, value)`` entries: against that node's option when the node is
    known (an option it does not have is refused), else against every node that has it."""
    for node, name, value in entries:
        known = node in NODE_OPTIONS
        if known and name not in NODE_OPTIONS[node]:
            raise ConfigError(f'{where}{node}: {name}: not an option of {node} (it is one of '
                              f'{", ".join(n for n, o in NODE_OPTIONS.items() if name in o)})')
        check_option(name, value, node if known else None, where)


def _profile_stem(what: str, name: str) -> str:
    # subjects are named like their files: 'subject_1' -> subject_1.yaml, 'none' -> subject_none
    if what == 'subject' and name.startswith('subject_'):
        return name
    return f'{what}_{name}'


def profile_names(what: str) -> list[str]:
    """Known profile names of ``what`` ('scenario', 'subject' or 'controller')."""
    names = []
    for p in sorted(config_dir().glob(f'{what}_*.yaml')):
        n = p.stem.split('_', 1)[1]
        names.append(p.stem if what == 'subject' and n != 'none' else n)
    return names


def profile_files(scenario: str, subject: str, controller: str) -> list[Path]:
    """The parameter files of a session: defaults, then scenario, subject, controller."""
    cdir = config_dir()
    files = [cdir / 'ulel.yaml']
    for what, val in (('scenario', scenario), ('subject', subject), ('controller', controller)):
        f = cdir / f'{_profile_stem(what, val)}.yaml'
        if not f.is_file():
            raise ConfigError(f'--{what}: unknown {what} {val!r} (no {f.name} in {cdir}; '
                              f'known: {", ".join(profile_names(what))})')
        files.append(f)
    return files


def parse_set(items) -> dict:
    """``['pso.particles=20', ...]`` -> ``{'pso.particles': 20}`` (values parsed as YAML)."""
    out = {}
    for item in items or ():
        if '=' not in item:
            raise ConfigError(f'--set {item}: expected section.key=value')
        k, v = item.split('=', 1)
        try:
            out[k.strip()] = yaml.safe_load(v)
        except yaml.YAMLError:
            raise ConfigError(f'--set {item}: value is not valid YAML') from None
    return out
