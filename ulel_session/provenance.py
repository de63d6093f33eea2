"""Provenance of a recording: config digest, software version, start time (no rclpy).

:func:`ulel_session.factory.session_info` adds the first two to every session info; the
recorder (and the batch bag writer) add the start time when recording starts.
"""
from __future__ import annotations

import functools
import hashlib
import json
import subprocess
import time
from pathlib import Path


def config_digest(cfg) -> str:
    """``sha256:<hex>`` of the resolved config (canonical JSON, sorted keys)."""
    text = json.dumps(cfg, sort_keys=True, separators=(',', ':'), default=str)
    return 'sha256:' + hashlib.sha256(text.encode('utf-8')).hexdigest()


@functools.lru_cache(maxsize=1)
def software_version() -> str:
    """``ulel <version>`` plus the git commit (``+dirty`` if modified) when run from a clone."""
    try:
        from importlib.metadata import version
        v = version('ulel')
    except Exception:
        v = 'unknown'
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(['git', '-C', str(root), 'describe', '--always', '--dirty',
                              '--abbrev=12'], capture_output=True, text=True, timeout=5)
        if out.returncode == 0 and out.stdout.strip():
            return f'ulel {v} ({out.stdout.strip()})'
    except (OSError, subprocess.SubprocessError):
        pass
    return f'ulel {v}'


def start_fields(now_ns: int | None = None) -> dict:
    """``start_time`` (ISO 8601 UTC) and ``start_time_ns`` of a recording starting now."""
    ns = time.time_ns() if now_ns is None else int(now_ns)
    sec, rem = divmod(ns, 1_000_000_000)
    iso = time.strftime('%Y-%m-%dT%H:%M:%S', time.gmtime(sec)) + f'.{rem // 1_000_000:03d}Z'
    return {'start_time': iso, 'start_time_ns': ns}
