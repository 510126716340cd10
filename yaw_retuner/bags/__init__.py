"""rosbag2-layout MCAP bags (docs/design.md §8): write, read and describe, with no rclpy.

`BagWriter` records already-serialised CDR messages the way rosbag2 Jazzy's MCAP storage plugin
does, so `ros2 bag`, Foxglove, rosbags and mcap_ros2 read the result; `read_bag` is our own
reader (a record scan of our own, mcap_ros2's CDR decoder on the bag's own schemas), which
survives truncated and unfinished recordings.
"""
from .errors import (BagError, BagNotFound, BagWriteError, DefinitionError, MessageTypeNotFound,
                     MissingTopics, NotAnMcapFile)
from .metadata import qos_yaml
from .msgdefs import message_definition, type_hash
from .reader import Bag, read_bag, require_topics
from .topic import TopicData
from .writer import BagWriter

__all__ = [
    "Bag", "BagError", "BagNotFound", "BagWriteError", "BagWriter", "DefinitionError",
    "MessageTypeNotFound", "MissingTopics", "NotAnMcapFile", "TopicData", "message_definition",
    "qos_yaml", "read_bag", "require_topics", "type_hash",
]
