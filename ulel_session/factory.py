"""Factories: the core objects of one session (plant, controller, PSO, scenario) built from a
config of the schema (:mod:`ulel_session.config`).

The batch loop (:mod:`ulel_session.batch`) and the nodes (plant_sim, hardware_bridge,
reference_generator, st_smc_controller, pso_gain_server) build their cores here, from the
same config, so a lockstep session of nodes reproduces the batch loop bit for bit. Layer 1
(see README, Design): imports the pure cores and the config, no rclpy, no application code.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ulel_control.st_smc import SuperTwistingController
from ulel_pso.pso import OnlinePSO
from ulel_sim.integrate import Plant

from . import config as C


@dataclass
class SessionCores:
    """The cores of one session (plant, controller, PSO, scenario), built from a config."""

    cfg: dict
    plant: Plant
    controller: SuperTwistingController
    pso: OnlinePSO | None
    scenario: object
    n_steps: int
    dt: float


def reference_at(scenario, k: int, dt: float) -> np.ndarray:
    """Reference rows ``(q_d, q_d', q_d'')`` at sample ``k``, shape (3, 2)."""
    return scenario.reference_rows(float(k * dt))


def disturbance_at(scenario, k: int, dt: float) -> np.ndarray:
    """Disturbance at sample ``k``, shape (2,), unit per ``scenario.disturbance_kind``."""
    return np.asarray(scenario.disturbance(float(k * dt)), dtype=float).reshape(2)


def plant_model(cfg):
    """The simulated plant's parameters: exoskeleton, wearer, then ``plant.model_error.*``
    (masses/inertias off the controller's nominal model by the given fractions)."""
    pl = cfg['plant']
    return C.plant_params(cfg).with_error(pl['model_error.mass'], pl['model_error.inertia'])


def make_plant(cfg) -> Plant:
    """The simulated plant of a session; its initial state is the reference at t = 0 unless
    ``plant.q0`` is given."""
    sc = C.scenario(cfg)
    q0 = cfg['plant']['q0'] or reference_at(sc, 0, cfg['session']['dt'])[0].tolist()
    return Plant(plant_model(cfg), dt=cfg['session']['dt'],
                 substeps=cfg['plant']['substeps'], q0=q0, qd0=(0.0, 0.0),
                 torque_limit=cfg['plant']['torque_limit'],
                 encoder_counts=cfg['plant']['encoder_counts'],
                 velocity_noise_std=cfg['plant']['velocity_noise_std'],
                 seed=cfg['session']['seed'],
                 command_delay=cfg['plant']['command_delay_samples'])


#: the command delay of the CANopen bridge: a command applies from the SYNC after its state
BRIDGE_DELAY_SAMPLES = 1


def plant_side_delay(cfg, bridge: bool = False) -> int:
    """The command delay (samples) the plant side declares: the bridge's SYNC, or
    ``plant.command_delay_samples`` of plant_sim."""
    if bridge:
        return BRIDGE_DELAY_SAMPLES
    return int(cfg.get('plant', {}).get('command_delay_samples', 0))


def assumed_delay(cfg, bridge: bool = False) -> int:
    """The delay the controller predicts over: ``controller.delay_samples``, or with -1
    (the default) the plant side's (:func:`plant_side_delay`; a node without the ``plant``
    section takes 0 and its /diagnostics says when the plant side declares another)."""
    d = int(cfg['controller'].get('delay_samples', -1))
    return plant_side_delay(cfg, bridge) if d < 0 else d


def resolve_delay(cfg, bridge: bool = False, explicit: bool = False) -> int:
    """Set ``controller.delay_samples`` of ``cfg`` to the plant side's delay where it is -1;
    returns it. A value from a parameter file that differs from the plant side's is
    refused (:class:`~ulel_session.config.ConfigError`, one line naming both) unless
    ``explicit`` (given with ``--set``: a mismatch experiment)."""
    c = cfg['controller']
    plant = plant_side_delay(cfg, bridge)
    d = int(c.get('delay_samples', -1))
    if d >= 0 and d != plant and not explicit:
        side = 'the bridge (one SYNC)' if bridge else 'plant.command_delay_samples'
        raise C.ConfigError(f'controller.delay_samples: {d} differs from the delay of the '
                            f'plant side, {plant} ({side}); leave it at -1 to follow the '
                            f'plant side, or give --set controller.delay_samples={d} for a '
                            f'mismatch experiment')
    c['delay_samples'] = plant if d < 0 else d
    return c['delay_samples']


def make_controller(cfg) -> SuperTwistingController:
    """The super-twisting controller of ``controller.mode`` with its initial gains."""
    c = cfg['controller']
    return SuperTwistingController(C.nominal_params(cfg), mode=c['mode'],
                                   gains=C.initial_gains(cfg), lam=c['lambda'],
                                   dt=cfg['session']['dt'], torque_limit=c['torque_limit'],
                                   z_max=c['z_max'], shtessel=C.shtessel_params(cfg),
                                   limits=C.joint_limits(cfg),
                                   discretization=c['discretization'],
                                   follow_delay=bool(c['follow_delay']),
                                   follow_hold=_follow_hold(cfg), **_prediction(cfg))


def _follow_hold(cfg) -> int:
    """Samples of evidence before the law follows another delay (real time: more, a late
    command looks like one more sample of delay)."""
    from ulel_control.predictor import DelayDetector
    rt = bool(cfg.get('session', {}).get('realtime', False))
    return DelayDetector.HOLD_REALTIME if rt else DelayDetector.HOLD


def _prediction(cfg) -> dict:
    c = cfg['controller']
    return dict(delay_samples=assumed_delay(cfg), observer_gain=c['observer_gain'],
                disturbance_estimate=c['disturbance_estimate'])


def make_pso(cfg) -> OnlinePSO:
    """The online PSO gain tuner (adaptive mode)."""
    c = cfg['controller']
    return OnlinePSO(C.pso_config(cfg), C.nominal_params(cfg).as_array(), C.gain_bounds(cfg),
                     lam=c['lambda'], dt=cfg['session']['dt'], torque_limit=c['torque_limit'],
                     z_max=c['z_max'], seed=cfg['session']['seed'],
                     discretization=c['discretization'], **_prediction(cfg))


def build(cfg) -> SessionCores:
    """Every core object of a session (the PSO only in adaptive mode)."""
    dt = cfg['session']['dt']
    n = int(round(cfg['session']['duration'] / dt))
    pso = make_pso(cfg) if cfg['controller']['mode'] == 'adaptive' else None
    return SessionCores(cfg, make_plant(cfg), make_controller(cfg), pso, C.scenario(cfg), n, dt)


