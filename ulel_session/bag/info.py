"""``ros2 bag info`` text (rosbag2_py format_bag_metadata.cpp)."""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Dict

# ---------------------------------------------------------------------------------------------
# ros2 bag info text
# ---------------------------------------------------------------------------------------------

def _format_size(size: int) -> str:
    value = float(size)
    units = ['B', 'KiB', 'MiB', 'GiB', 'TiB']
    i = 0
    while value >= 1024 and i < 4:
        value /= 1024
        i += 1
    return f'{value:.0f} {units[i]}' if i == 0 else f'{value:.1f} {units[i]}'


def _format_time(ns: int) -> str:
    ms = ns // 1_000_000
    sec, frac = divmod(ms, 1000)
    lt = time.localtime(sec)
    return f'{time.strftime("%b %e %Y %H:%M:%S", lt)}.{frac:03d} ({sec}.{frac:03d})'


_PROVENANCE_KEYS = ('controller', 'scenario', 'subject', 'seed', 'initial_gains',
                    'config_digest', 'software_version', 'start_time', 'subject_id',
                    'operator', 'notes')


def _provenance(text: str) -> str:
    """``key=value`` of the provenance fields of a session info JSON ('' if none)."""
    try:
        doc = json.loads(text) if text else {}
    except ValueError:
        return ''
    if not isinstance(doc, dict):
        return ''
    return ', '.join(f'{k}={doc[k]}' for k in _PROVENANCE_KEYS
                     if doc.get(k) not in (None, ''))


def format_info(info: Dict[str, Any]) -> str:
    """Render :meth:`BagReader.info` like ``ros2 bag info`` (format_bag_metadata.cpp).

    Parameters
    ----------
    info : dict
        As returned by :meth:`BagReader.info`.

    Returns
    -------
    str
        Multi-line text (fields padded to 19 columns, one topic per line), plus a
        ``Compression`` line and a warning line for truncated files.
    """
    pad = ' ' * 19
    lines = ['']
    names = [Path(f['path']).name for f in info['files']]
    lines.append('Files:             ' + (names[0] if names else ''))
    lines.extend(pad + n for n in names[1:])
    lines.append('Bag size:          ' + _format_size(info['bag_size']))
    lines.append('Storage id:        ' + info['storage_identifier'])
    lines.append('ROS Distro:        ' + (info['ros_distro'] or 'unknown'))
    dur_ms = info['duration_ns'] // 1_000_000
    lines.append(f'Duration:          {dur_ms // 1000}.{dur_ms % 1000:03d}s')
    if info.get('time_base') == 'sim':
        # log times are the session's own (simulated) time, from t = 0
        lines.append(f'Start:             {info["start_ns"] / 1e9:.3f} s (sim time)')
        lines.append(f'End:               {info["end_ns"] / 1e9:.3f} s (sim time)')
    else:
        lines.append('Start:             ' + _format_time(info['start_ns']))
        lines.append('End:               ' + _format_time(info['end_ns']))
    lines.append(f'Messages:          {info["message_count"]}')
    topic_lines = [f'Topic: {t["name"]} | Type: {t["type"]} | Count: {t["count"]} | '
                   f'Serialization Format: {t["serialization_format"]}' for t in info['topics']]
    lines.append('Topic information: ' + (topic_lines[0] if topic_lines else ''))
    lines.extend(pad + t for t in topic_lines[1:])
    session = info.get('session') or {}
    if info.get('time_base'):
        lines.append('Time base:         ' + {'sim': 'sim time (lockstep sample time)',
                                              'receive': 'receive time (wall clock)'}.get(
                                                  info['time_base'], info['time_base']))
    if session:
        lines.append('Complete:          ' + ('yes' if info.get('complete') else
                                              'NO (the recording did not end cleanly)'))
        prov = _provenance(session.get('session_info', ''))
        if prov:
            lines.append('Session:           ' + prov)
    comp = ', '.join(info['compression']) or 'none'
    lines.append(f'Compression:       {comp} ({info["chunk_count"]} chunks)')
    for f in info['files']:
        if f['truncated']:
            lines.append(f'WARNING:           {Path(f["path"]).name} is truncated '
                         f'({f["dropped_bytes"]} bytes unreadable); run `ulel-bag recover`')
    return '\n'.join(lines) + '\n'
