"""Factories: the core objects of one session (plant, controller, PSO, scenario) built from a
config of the schema (:mod:`ulel_session.config`), and the typed builders they use
(:func:`gain_bounds`, :func:`scenario`, :func:`joint_limits`, ...); :func:`load_config`
(defaults, parameter files, ``--set``) ends with :func:`validate`, which builds each of them
once so that a bad value fails at load time with a one-line error naming it.

The batch loop (:mod:`ulel_session.batch`) and the nodes (plant_sim, hardware_bridge,
reference_generator, st_smc_controller, pso_gain_server) build their cores here, from the
same config, so a lockstep session of nodes reproduces the batch loop bit for bit. Layer 1
(see README, Design): imports the pure cores and the config, no rclpy, no application code.
"""
from __future__ import annotations

from dataclasses import dataclass

from pathlib import Path

import numpy as np

from ulel_control.gains import GainBounds
from ulel_control.st_smc import ShtesselParams, SuperTwistingController
from ulel_pso.pso import OnlinePSO, PSOConfig
from ulel_sim.integrate import Plant
from ulel_sim.model import ModelParams
from ulel_sim.scenarios import Scenario, make_scenario
from ulel_sim.wearer import Subject

from . import config as C
from . import nominal as _nominal
from . import provenance


# ---------------------------------------------------------------------------- config -> cores

def load_config(files, sets: dict | None = None) -> dict:
    """Defaults, then the parameter files (rcl's precedence), then ``sets``; all checked."""
    cfg = C.defaults()
    parts = [(f, C.read_params_file(Path(f), split=True)) for f in files]
    # as rcl resolves a node's parameters: every /** entry in file order, then every entry
    # under a node's own name in file order (a node key beats /** even from an earlier file)
    for f, (wild, _) in parts:
        C.merge_params(cfg, wild, where=f'{f}: ')
    for f, (_, named) in parts:
        C.merge_params(cfg, named, where=f'{f}: ')
    for f, _ in parts:
        C.check_node_options(C.read_node_options(Path(f)), where=f'{f}: ')
    if sets:
        opts = {k: v for k, v in sets.items() if C._is_option(k)}
        C.merge_params(cfg, {k: v for k, v in sets.items() if k not in opts}, where='--set ')
        C.check_node_options([('*', k, v) for k, v in opts.items()], where='--set ')
    validate(cfg)
    return cfg


def model_params(cfg) -> ModelParams:
    try:
        return ModelParams(**{k: v for k, v in cfg['model'].items() if k != 'source'})
    except ValueError as exc:
        raise C.ConfigError(str(exc)) from None


def subject(cfg) -> Subject | None:
    s = cfg['subject']
    if not s['present']:
        return None
    try:
        return Subject(s['profile'], s['mass_kg'], s['height_m'])
    except ValueError as exc:
        raise C.ConfigError(str(exc)) from None


def plant_params(cfg) -> ModelParams:
    from ulel_sim.wearer import with_wearer
    return with_wearer(model_params(cfg), subject(cfg))


def nominal_params(cfg) -> ModelParams:
    """The controller's and the PSO's model: ``model.source`` (ulel_session/nominal.py)."""
    if cfg['model'].get('source', 'physical') == 'identified':
        try:
            return _nominal.identified_params(cfg['identified'], model_params(cfg))
        except _nominal.NominalError as exc:
            raise C.ConfigError(str(exc)) from None
    if cfg['controller']['nominal_subject']:
        return plant_params(cfg)
    return model_params(cfg)


def scenario(cfg) -> Scenario:
    sc = cfg['scenario']
    over = {k: sc[k] for k in ('reference', 'disturbance', 'disturbance_kind') if sc[k]}
    over['disturbance_amplitude'] = sc['disturbance_amplitude']
    over['fourier'] = {'period': sc['fourier.period'], 'ramp_time': sc['fourier.ramp_time'],
                       'offset': sc['fourier.offset'],
                       'sin': [sc['fourier.sin_shoulder'], sc['fourier.sin_elbow']],
                       'cos': [sc['fourier.cos_shoulder'], sc['fourier.cos_elbow']]}
    try:
        return make_scenario(sc['name'], over)
    except ValueError as exc:
        raise C.ConfigError(str(exc)) from None


def gain_bounds(cfg) -> GainBounds:
    try:
        return GainBounds.from_mapping(cfg['gains'])
    except ValueError as exc:
        raise C.ConfigError(str(exc)) from None


def pso_config(cfg) -> PSOConfig:
    try:
        return PSOConfig.from_mapping(cfg['pso'])
    except ValueError as exc:
        raise C.ConfigError(str(exc)) from None


def shtessel_params(cfg) -> ShtesselParams:
    try:
        return ShtesselParams(**cfg['shtessel'])
    except ValueError as exc:
        raise C.ConfigError(str(exc)) from None


def joint_limits(cfg):
    """The range of motion of the ``limits`` section (:class:`~ulel_control.safety.JointLimits`)."""
    from ulel_control.safety import JointLimits
    lim = cfg['limits']
    try:
        return JointLimits(tuple(lim['q_min']), tuple(lim['q_max']), float(lim['soft_zone']))
    except ValueError as exc:
        raise C.ConfigError(str(exc)) from None


def session_info(cfg, source: str) -> dict:
    """What a recording stores about its session (custom_data ``ulel.session_info``)."""
    return {
        'source': source,
        'controller': cfg['controller']['mode'],
        'scenario': cfg['scenario']['name'],
        'subject': cfg['subject']['profile'],
        'seed': cfg['session']['seed'],
        'initial_gains': cfg['controller']['initial_gains'],
        'dt': cfg['session']['dt'],
        'duration': cfg['session']['duration'],
        'realtime': bool(cfg['session']['realtime']),
        'torque_limit': [float(x) for x in cfg['plant']['torque_limit']],
        # the law variant and plant realism: a summary made from the bag names its variant
        'controller_profile': cfg['controller']['profile'] or cfg['controller']['mode'],
        'discretization': cfg['controller']['discretization'],
        'prediction': cfg['pso']['prediction'],
        'command_delay_samples': cfg['plant']['command_delay_samples'],
        'delay_samples': cfg['controller']['delay_samples'],    # what the law predicts over
        'model_error': {'mass': cfg['plant']['model_error.mass'],
                        'inertia': cfg['plant']['model_error.inertia']},
        'k1_max': [float(x) for x in cfg['gains']['k1_max']],
        'disturbance_kind': scenario(cfg).disturbance_kind,
        # the controller's and PSO's model: physical, or identified with its provenance
        'nominal_model': _nominal.provenance(cfg),
        # provenance (bags): which config and which code produced the recording
        'config_digest': provenance.config_digest(cfg),
        'software_version': provenance.software_version(),
    }


def initial_gains(cfg) -> np.ndarray:
    """Gains of the first sample, shape (4,).

    ``classic`` uses ``controller.classic_gains``. Otherwise ``controller.initial_gains``:
    ``good`` draws K1 ~ U[1, 5], K2 ~ U[1, 3] per joint (the paper's "good K") from the
    session seed; ``bad`` is ``controller.bad_gains``; or four comma-separated numbers.
    Adaptive gains are projected into the feasible set (no rate limit at start).
    """
    c = cfg['controller']
    theta = _initial_theta(cfg)
    if c['mode'] == 'classic':       # fixed gains; the start was only checked
        return np.asarray(c['classic_gains'], dtype=float)
    if c['mode'] == 'adaptive':
        theta = gain_bounds(cfg).project(theta)
    return theta


def _initial_theta(cfg) -> np.ndarray:
    """``controller.initial_gains`` as four numbers, before projection (raises C.ConfigError
    on a bad spec; what :func:`validate` checks, without loading a numba kernel)."""
    c = cfg['controller']
    spec = c['initial_gains']
    if spec == 'good':
        rng = np.random.Generator(np.random.PCG64([cfg['session']['seed'], 7]))
        theta = np.concatenate([rng.uniform(1.0, 5.0, 2), rng.uniform(1.0, 3.0, 2)])
    elif spec == 'bad':
        theta = np.asarray(c['bad_gains'], dtype=float)
    else:
        try:
            theta = np.array([float(x) for x in spec.split(',')])
        except ValueError:
            theta = np.array([])
        if theta.size != 4 or not np.all(np.isfinite(theta)) or np.any(theta <= 0):
            raise C.ConfigError(f"controller.initial_gains: expected 'good', 'bad' or four "
                              f"positive numbers K1_1,K1_2,K2_1,K2_2, got {spec!r}")
    return theta


def validate(cfg) -> None:
    """Cross-field checks: build every core object once so a bad value fails here."""
    from ulel_sim.integrate import Plant
    for sec, key in (('plant', 'torque_limit'), ('controller', 'torque_limit'),
                     ('scenario', 'disturbance_amplitude'), ('gains', 'delta'),
                     ('gains', 'k1_min'), ('gains', 'k1_max'), ('gains', 'k2_max')):
        want = 2
        if len(cfg[sec][key]) != want:
            raise C.ConfigError(f'{sec}.{key}: expected {want} values (shoulder, elbow), got '
                              f'{len(cfg[sec][key])}')
    for sec, key in (('controller', 'classic_gains'), ('controller', 'bad_gains'),
                     ('gains', 'rate_limit')):
        if len(cfg[sec][key]) != 4:
            raise C.ConfigError(f'{sec}.{key}: expected 4 values (K1_1, K1_2, K2_1, K2_2)')
    lam_dt = cfg['controller']['lambda'] * cfg['session']['dt']
    if lam_dt > C.LAMBDA_DT_MAX:
        raise C.ConfigError(f"controller.lambda: lambda * dt = {lam_dt:.6g} > {C.LAMBDA_DT_MAX} "
                          f"(discrete stability of the sliding surface: lambda <= "
                          f"{C.LAMBDA_DT_MAX / cfg['session']['dt']:.6g} 1/s at this dt)")
    if cfg['plant']['q0'] and len(cfg['plant']['q0']) != 2:
        raise C.ConfigError('plant.q0: expected 2 values (shoulder, elbow) or an empty list')
    pp = plant_params(cfg)
    nominal_params(cfg)            # an identified model that no links have fails here
    try:
        Plant(pp, dt=cfg['session']['dt'], substeps=cfg['plant']['substeps'],
              torque_limit=cfg['plant']['torque_limit'])
    except ValueError as exc:
        raise C.ConfigError(str(exc)) from None
    scenario(cfg)
    gain_bounds(cfg)
    pso_config(cfg)
    shtessel_params(cfg)
    joint_limits(cfg)
    _initial_theta(cfg)          # (the projection cannot fail)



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
    return plant_params(cfg).with_error(pl['model_error.mass'], pl['model_error.inertia'])


def make_plant(cfg) -> Plant:
    """The simulated plant of a session; its initial state is the reference at t = 0 unless
    ``plant.q0`` is given."""
    sc = scenario(cfg)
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
    return SuperTwistingController(nominal_params(cfg), mode=c['mode'],
                                   gains=initial_gains(cfg), lam=c['lambda'],
                                   dt=cfg['session']['dt'], torque_limit=c['torque_limit'],
                                   z_max=c['z_max'], shtessel=shtessel_params(cfg),
                                   limits=joint_limits(cfg),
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
    return OnlinePSO(pso_config(cfg), nominal_params(cfg).as_array(), gain_bounds(cfg),
                     lam=c['lambda'], dt=cfg['session']['dt'], torque_limit=c['torque_limit'],
                     z_max=c['z_max'], seed=cfg['session']['seed'],
                     discretization=c['discretization'], **_prediction(cfg))


def build(cfg) -> SessionCores:
    """Every core object of a session (the PSO only in adaptive mode)."""
    dt = cfg['session']['dt']
    n = int(round(cfg['session']['duration'] / dt))
    pso = make_pso(cfg) if cfg['controller']['mode'] == 'adaptive' else None
    return SessionCores(cfg, make_plant(cfg), make_controller(cfg), pso, scenario(cfg), n, dt)


