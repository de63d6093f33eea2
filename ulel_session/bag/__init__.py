"""rosbag2 (ROS 2 Jazzy) compatible MCAP bags: write, read, inspect, recover.

One package, one module per concern (``from ulel_session.bag import X`` keeps working):
:mod:`.interfaces` (interface files, full definition text, type hash, the one
``message_class``/``decode``), :mod:`.qos`, :mod:`.metadata` (metadata.yaml),
:mod:`.writer` (:class:`BagWriter`), :mod:`.mcap_file` (the hand-written MCAP parser),
:mod:`.reader` (:class:`BagReader`), :mod:`.recover` (``recover``/``reindex``),
:mod:`.info` (``ros2 bag info`` text), :mod:`.cdr` (the one CDR fast path) and
:mod:`.common` (errors, constants, the provenance record names).

A ULEL session is recorded as a rosbag2 bag directory::

    <directory>/
        metadata.yaml          rosbag2 metadata, version 9 (Jazzy)
        session_0.mcap         MCAP, profile ``ros2``
        session_1.mcap         (only when splitting)

Each MCAP file carries what ``rosbag2_storage_mcap`` writes, so ``ros2 bag info``,
``ros2 bag play``, Foxglove, PlotJuggler and ``rosbags`` open it:

* one Schema per message type: name ``pkg/msg/Type``, encoding ``ros2msg``, data the full
  definition text built exactly like rosbag2's ``LocalMessageDefinitionSource`` (see
  :func:`message_definition`);
* one Channel per topic: message encoding ``cdr``, metadata ``offered_qos_profiles`` (the
  YAML that ``rosbag2_storage::serialize_rclcpp_qos_vector`` writes) and ``topic_type_hash``
  (``RIHS01_...``);
* messages as the CDR bytes given to :meth:`BagWriter.write`, never re-encoded;
* a Metadata record named ``rosbag2`` with ``serialized_metadata`` (the bag metadata as
  ``YAML::convert<BagMetadata>::encode`` lays it out) and ``ROS_DISTRO``;
* zstd / lz4 / uncompressed chunks with message indexes, chunk indexes, statistics, summary
  and summary offsets (written by the ``mcap`` package's writer).

This module imports no rclpy: type hashes and definitions are plain file reads under
``<prefix>/share/<pkg>/msg/``. Only :func:`decode`, :func:`message_class` and
:func:`qos_profile_from_dict` import rclpy / message packages, lazily.

Sources followed (ros2/rosbag2, read while writing this module):

* ``rosbag2_cpp/src/rosbag2_cpp/message_definitions/local_message_definition_source.cpp`` and
  ``rosbag2_cpp/test/rosbag2_cpp/test_local_message_definition_source.cpp``: full text
  algorithm;
* ``rosbag2_storage_mcap/src/mcap_storage.cpp``: schema/channel/metadata records;
* ``rosbag2_storage/src/rosbag2_storage/qos.cpp``: QoS YAML keys and enum encoding;
* ``rosbag2_storage/include/rosbag2_storage/yaml.hpp``: metadata layout;
* ``rosbag2_cpp/src/rosbag2_cpp/writers/sequential_writer.cpp``: split rules, per-file and
  bag metadata bookkeeping, file naming ``<name>_<index>.mcap``;
* ``rosbag2_py/src/rosbag2_py/format_bag_metadata.cpp``: ``ros2 bag info`` text.
"""
from .common import (  # noqa: F401
    DEFAULT_CHUNK_SIZE, MAX_RECURSION_DEPTH, MCAP_MAGIC, METADATA_VERSION, ROS_DISTRO,
    SESSION_END_RECORD, SESSION_INFO_KEY, SESSION_RECORD, BagError, BagMessage,
    BagTruncatedError)
from .info import format_info  # noqa: F401
from .interfaces import (decode, find_interface_file, message_class,  # noqa: F401
                         message_definition, schema_text, split_type_name, type_hash)
from .qos import (parse_qos_profiles, qos_profile_from_dict, qos_profile_to_dict,  # noqa: F401
                  qos_profiles_yaml)
from .reader import BagReader  # noqa: F401
from .recover import recover, reindex  # noqa: F401
from .writer import BagWriter  # noqa: F401

__all__ = [
    'BagError', 'BagTruncatedError', 'BagMessage', 'BagWriter', 'BagReader',
    'schema_text', 'message_definition', 'type_hash', 'split_type_name', 'find_interface_file',
    'qos_profiles_yaml', 'qos_profile_to_dict', 'parse_qos_profiles', 'qos_profile_from_dict',
    'recover', 'reindex', 'format_info', 'decode', 'message_class',
    'ROS_DISTRO', 'METADATA_VERSION', 'DEFAULT_CHUNK_SIZE', 'SESSION_INFO_KEY',
    'SESSION_RECORD', 'SESSION_END_RECORD',
]
