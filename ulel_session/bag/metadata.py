"""rosbag2 ``metadata.yaml`` (BagMetadata) build, write and read."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, List, Optional

from .common import BagError, METADATA_VERSION, _STORAGE_ID, _one_line

# ---------------------------------------------------------------------------------------------
# metadata.yaml
# ---------------------------------------------------------------------------------------------

def _yaml_dump(doc: Any) -> str:
    """Block-style YAML close to yaml-cpp's output (indented sequences, ``~`` for null)."""
    import yaml

    class _Dumper(yaml.SafeDumper):
        def increase_indent(self, flow=False, indentless=False):
            return super().increase_indent(flow, False)

    _Dumper.add_representer(
        type(None), lambda dumper, _: dumper.represent_scalar('tag:yaml.org,2002:null', '~'))
    return yaml.dump(doc, Dumper=_Dumper, default_flow_style=False, sort_keys=False,
                     allow_unicode=True, width=1 << 16)


def _bag_metadata(files: List[Dict[str, Any]], topics: List[Dict[str, Any]],
                  ros_distro: str, custom_data: Optional[Dict[str, str]]) -> Dict[str, Any]:
    """The ``BagMetadata`` mapping (``YAML::convert<rosbag2_storage::BagMetadata>::encode``).

    ``files`` items: ``path, start, end, count``; ``topics`` items: ``name, type,
    serialization_format, offered_qos_profiles (list), type_description_hash, count``.
    """
    nonempty = [f for f in files if f['count']]
    start = min((f['start'] for f in nonempty), default=0)
    end = max((f['end'] for f in nonempty), default=0)
    return {
        'version': METADATA_VERSION,
        'storage_identifier': _STORAGE_ID,
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f['count'] for f in files),
        'topics_with_message_count': [
            {'topic_metadata': {
                'name': t['name'],
                'type': t['type'],
                'serialization_format': t['serialization_format'],
                'offered_qos_profiles': list(t['offered_qos_profiles']),
                'type_description_hash': t['type_description_hash'],
            }, 'message_count': t['count']}
            for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f['path'] for f in files],
        'files': [{
            'path': f['path'],
            'starting_time': {'nanoseconds_since_epoch': f['start'] if f['count'] else 0},
            'duration': {'nanoseconds': (f['end'] - f['start']) if f['count'] else 0},
            'message_count': f['count'],
        } for f in files],
        'custom_data': dict(custom_data) if custom_data else None,
        'ros_distro': ros_distro,
    }


def _write_metadata_yaml(directory: Path, meta: Dict[str, Any]) -> Path:
    target = directory / 'metadata.yaml'
    tmp = directory / 'metadata.yaml.tmp'
    tmp.write_text(_yaml_dump({'rosbag2_bagfile_information': meta}), encoding='utf-8')
    os.replace(tmp, target)
    return target



def _read_metadata_yaml(path: Path) -> Dict[str, Any]:
    import yaml
    try:
        doc = yaml.safe_load(path.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise BagError(f'{path}: unreadable metadata.yaml: {_one_line(exc)}') from None
    info = doc.get('rosbag2_bagfile_information') if isinstance(doc, dict) else None
    if not isinstance(info, dict):
        raise BagError(f'{path}: not a rosbag2 metadata.yaml (no rosbag2_bagfile_information)')
    return info
