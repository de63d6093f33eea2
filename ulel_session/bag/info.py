"""``ros2 bag info`` text (rosbag2_py format_bag_metadata.cpp)."""
from __future__ import annotations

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
    lines.append('Start:             ' + _format_time(info['start_ns']))
    lines.append('End:               ' + _format_time(info['end_ns']))
    lines.append(f'Messages:          {info["message_count"]}')
    topic_lines = [f'Topic: {t["name"]} | Type: {t["type"]} | Count: {t["count"]} | '
                   f'Serialization Format: {t["serialization_format"]}' for t in info['topics']]
    lines.append('Topic information: ' + (topic_lines[0] if topic_lines else ''))
    lines.extend(pad + t for t in topic_lines[1:])
    comp = ', '.join(info['compression']) or 'none'
    lines.append(f'Compression:       {comp} ({info["chunk_count"]} chunks)')
    for f in info['files']:
        if f['truncated']:
            lines.append(f'WARNING:           {Path(f["path"]).name} is truncated '
                         f'({f["dropped_bytes"]} bytes unreadable); run `ulel-bag recover`')
    return '\n'.join(lines) + '\n'
