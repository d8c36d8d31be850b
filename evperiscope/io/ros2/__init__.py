"""ROS 2 bags: event sources (MCAP and sqlite ``.db3``), the other streams, and an MCAP writer.

:class:`McapEventSource` and :class:`Db3EventSource` stream the events of one
topic in chunks of bounded size (one MCAP chunk / one sqlite row at a time).
The event topic is found by message type: the EventArray types (decoded in
one compiled pass over the CDR bytes, :mod:`evperiscope.io.cdr`) or
``event_camera_msgs/msg/EventPacket`` (payload decoded by
:mod:`evperiscope.io.codecs`, event time = ``time_base`` + decoded sensor
time; an ``evt3`` stream with ``time_base == 0`` carries only the camera
clock, which is mapped onto the first packet's header stamp). A truncated
MCAP yields the events before the cut and warns
(:class:`~evperiscope.errors.DataWarning`) with the bytes lost;
``strict=True`` makes it an :class:`~evperiscope.errors.InputError`.

Modules, one job each: :mod:`.mcap_file` (MCAP records), :mod:`.bag` (a bag
of storage files), :mod:`.decode` (event messages to arrays, shared with
ROS 1), :mod:`.sources` (the event sources), :mod:`.streams` (poses,
odometry, images, camera info), :mod:`.writer` (:class:`McapWriter`),
:mod:`.messages` (message definitions and the rosbags typestore).
"""

from __future__ import annotations

from .bag import SQLITE_MAGIC, Bag, list_topics, rosbags_messages
from .decode import (BagEventSource, _EventDecoder, clip_to_sensor_if, counts_and_range, estimate_events,
                     event_topic_type)
from .mcap_file import MCAP_MAGIC
from .sources import Db3EventSource, McapEventSource, _Ros2EventSource
from .streams import (check_topic, collect_poses, image_to_array, iter_images, iter_poses, read_camera_info,
                      read_odometry, read_poses)
from .writer import McapWriter

__all__ = ["Bag", "McapEventSource", "Db3EventSource", "McapWriter", "read_poses", "read_odometry",
           "iter_images", "image_to_array", "read_camera_info", "list_topics", "iter_poses", "check_topic",
           "collect_poses", "rosbags_messages", "BagEventSource", "clip_to_sensor_if", "counts_and_range",
           "estimate_events", "event_topic_type", "MCAP_MAGIC", "SQLITE_MAGIC", "_EventDecoder",
           "_Ros2EventSource"]
