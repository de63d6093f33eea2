"""Constants, errors and the message tuple shared by the bag modules."""
from __future__ import annotations

from typing import NamedTuple

ROS_DISTRO = 'jazzy'
"""The ROS distribution written into bags."""
METADATA_VERSION = 9
"""rosbag2 metadata version of Jazzy (QoS enums as strings, QoS list in metadata.yaml)."""
DEFAULT_CHUNK_SIZE = 768 * 1024
"""MCAP chunk size: the default of the MCAP C++ writer used by rosbag2_storage_mcap."""
MAX_RECURSION_DEPTH = 50
"""``ROSBAG2_CPP_LOCAL_MESSAGE_DEFINITION_SOURCE_MAX_RECURSION_DEPTH``."""

MCAP_MAGIC = b'\x89MCAP0\r\n'
_SEPARATOR = '=' * 80
_STORAGE_ID = 'mcap'
_LIBRARY_NAME = 'ulel_session.bag'


SESSION_INFO_KEY = 'ulel.session_info'
"""``custom_data`` key of the session info JSON in metadata.yaml."""
SESSION_RECORD = 'ulel.session'
"""MCAP Metadata record written at the start of each file: provenance (``session_info`` JSON,
``time_base``, ``start_time_ns``, ``file_index``)."""
SESSION_END_RECORD = 'ulel.session_end'
"""MCAP Metadata record written by a clean close (``complete: 'true'``)."""
TIME_BASES = ('sim', 'receive')
"""``time_base`` values: ``sim`` (log time = the sample's sim time, lockstep) or ``receive``
(log time = wall-clock receive time, real time)."""


class BagError(Exception):
    """A bag or bag file cannot be used; the message names the file and the reason."""


class BagTruncatedError(BagError):
    """An MCAP file ends without summary and footer (e.g. the recorder was killed)."""


class BagMessage(NamedTuple):
    """One recorded message, as read back from a bag.

    Attributes
    ----------
    topic : str
        Topic name.
    type_name : str
        Message type, e.g. ``'sensor_msgs/msg/JointState'``.
    data : bytes
        The CDR bytes exactly as recorded.
    log_time_ns : int
        Receive (log) time in nanoseconds.
    publish_time_ns : int
        Publish (send) time in nanoseconds.
    """

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int

def _one_line(exc: BaseException) -> str:
    """An exception as one line (YAML errors span several)."""
    problem = getattr(exc, 'problem', None)
    mark = getattr(exc, 'problem_mark', None)
    if problem and mark is not None:
        return f'{problem} at line {mark.line + 1}, column {mark.column + 1}'
    return ' '.join(str(exc).split())
