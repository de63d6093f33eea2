"""The outcome of a session: was it a good run? (the launcher side; no rclpy).

A session that ran to its end can still be a bad one: the plant spent samples in its safe
state (the arm hung limp) for a reason other than an e-stop, or the loop missed its
deadlines. :func:`session_quality` gathers the figures (the ``quality`` block of
``summary.json`` when ``ulel-analyze`` wrote one; otherwise the same figures from the
plant's final ``/diagnostics`` values (its ``steps``/``safe_steps`` keys), or the older
counter names the plant published before them) and :func:`assess` turns them into
failures (the launcher exits non-zero with them as its one-line reason) and warnings (a
degraded run, printed visibly).
"""
from __future__ import annotations

import math

#: The figures of the summary's ``quality`` block, in its order.
QUALITY_KEYS = ('complete', 'missing_samples', 'steps', 'deadline_misses', 'miss_rate',
                'latency_p99_s', 'latency_max_s', 'jitter_p99_s', 'safe_steps',
                'safe_steps_estop', 'safe_time_s', 'watchdog_trips', 'rejected_inputs')

# quality key <- plant /diagnostics keys (today's names first, then those of older bags)
_FROM_DIAGNOSTICS = {
    'steps': ('steps', 'step'),
    'deadline_misses': ('deadline_misses',),
    'latency_p99_s': ('latency_s.p99',),
    'latency_max_s': ('latency_s.max',),
    'jitter_p99_s': ('period_jitter_s.p99',),
    'safe_steps_estop': ('safe_steps_estop', 'estop_samples'),
    'watchdog_trips': ('watchdog_trips',),
    'rejected_inputs': ('rejected',),
}


def _number(v):
    """``v`` as a float (diagnostics values are strings); None when absent or not a number."""
    if v is None or isinstance(v, bool):
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def quality_from_diagnostics(values: dict, dt: float) -> dict:
    """The ``quality`` figures from a plant's final ``/diagnostics`` values (strings).

    ``safe_steps`` is the plant's ``safe_steps`` or, from a plant that predates it, the sum
    of its ``safe_samples`` (watchdog), ``limit_samples`` and ``estop_samples`` counters.
    ``complete`` and ``missing_samples`` are recording figures: None here.
    """
    q = dict.fromkeys(QUALITY_KEYS)
    for key, names in _FROM_DIAGNOSTICS.items():
        for n in names:
            x = _number(values.get(n))
            if x is not None:
                q[key] = x
                break
    safe = _number(values.get('safe_steps'))
    if safe is None:
        parts = [_number(values.get(k)) for k in ('safe_samples', 'limit_samples',
                                                  'estop_samples')]
        if any(p is not None for p in parts):
            safe = sum(p for p in parts if p is not None)
    q['safe_steps'] = safe
    for k in ('steps', 'deadline_misses', 'safe_steps', 'safe_steps_estop', 'watchdog_trips',
              'rejected_inputs'):
        if q[k] is not None:
            q[k] = int(q[k])
    if q['steps'] and q['deadline_misses'] is not None:
        q['miss_rate'] = q['deadline_misses'] / q['steps']
    if q['safe_steps'] is not None:
        q['safe_time_s'] = q['safe_steps'] * dt
    return q


def session_quality(summary: dict | None, plant_values: dict | None, dt: float) -> dict:
    """The session's ``quality``: the recording's block first, the plant's figures for gaps.

    Parameters
    ----------
    summary : dict or None
        ``summary.json`` (``ulel-analyze``); its ``quality`` block is preferred when present.
        Without one, the plant's values it recorded (``summary['diagnostics'][plant]``) are
        used before ``plant_values``.
    plant_values : dict or None
        The plant's final ``/diagnostics`` values as the launcher received them.
    dt : float
        Sample period (s).
    """
    q = dict.fromkeys(QUALITY_KEYS)
    sources = []
    if summary and isinstance(summary.get('quality'), dict):
        sources.append(summary['quality'])
    if plant_values:
        sources.append(quality_from_diagnostics(plant_values, dt))
    for src in sources:
        for k in QUALITY_KEYS:
            if q[k] is None and src.get(k) is not None:
                q[k] = src[k]
    return q


def latched_at_end(values: dict | None) -> str | None:
    """Why the plant side ended latched in a safe state other than an e-stop (None: it did
    not), from its final ``/diagnostics``: the bridge's own latch (``bridge.safe``, with
    ``bridge.reason``) or a joint-limit trip (``limit_tripped``), unless it is still
    e-stopped (the arm hung by gravity is the e-stop's doing). These latches have no
    sample count in a plant that predates its ``safe_steps`` key."""
    v = values or {}
    if v.get('estopped') == 'True':     # still e-stopped: what followed is the e-stop's
        return None
    if v.get('bridge.safe') == 'True' and v.get('bridge.reason') != 'stopped':
        # ('stopped': the planned stop at the session's end, no latch before it)
        return 'latched: ' + (v.get('bridge.reason') or 'bridge safe state')
    if v.get('limit_tripped') == 'True':
        return 'latched: joint limit'
    return None


def _pct(x: float) -> str:
    return f'{100.0 * x:.3g} %'


def assess(quality: dict, *, realtime: bool, max_miss_rate: float, dt: float,
           safe_reason: str = '', plant: str = 'plant_sim',
           latched: str | None = None) -> tuple[list[str], list[str]]:
    """``(failures, warnings)`` of a session that ran to its end.

    Failures: samples in the safe state other than e-stop ones (``safe_steps -
    safe_steps_estop``; the reason of the last entry when known); in real time, a deadline
    miss rate above ``max_miss_rate``; a plant side that ended latched (``latched``, see
    :func:`latched_at_end`). Warnings (a degraded run): watchdog trips, deadline
    misses under the threshold, e-stopped samples, refused inputs, samples missing from the
    recording, a recording not closed cleanly.
    """
    fail, warn = [], []
    safe = quality.get('safe_steps')
    estop = quality.get('safe_steps_estop') or 0
    if safe is not None and safe - estop > 0:
        n = int(safe - estop)
        why = f': {safe_reason}' if safe_reason else ''
        fail.append(f'{plant} was in its safe state for {n} samples ({n * dt:.3g} s) '
                    f'without an e-stop{why}')
    if latched and not fail:
        fail.append(f'{plant} ended in its safe state without an e-stop ({latched})')
    misses = quality.get('deadline_misses')
    rate = quality.get('miss_rate')
    if rate is None and misses is not None and quality.get('steps'):
        rate = misses / quality['steps']
    if realtime and rate is not None:
        if rate > max_miss_rate:
            fail.append(f'{plant}: deadline misses {int(misses or 0)} of {quality.get("steps")} '
                        f'samples ({_pct(rate)}) exceed --max-miss-rate {_pct(max_miss_rate)}')
        elif misses:
            warn.append(f'{int(misses)} deadline misses ({_pct(rate)})')
    if quality.get('watchdog_trips'):
        warn.append(f'{int(quality["watchdog_trips"])} watchdog trips')
    if estop:
        warn.append(f'e-stopped for {int(estop)} samples')
    if quality.get('rejected_inputs'):
        warn.append(f'{int(quality["rejected_inputs"])} inputs refused')
    if quality.get('missing_samples'):
        warn.append(f'{int(quality["missing_samples"])} samples missing from the recording')
    if quality.get('complete') is False:
        warn.append('the recording was not closed cleanly')
    return fail, warn
