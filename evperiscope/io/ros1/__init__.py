"""ROS 1 bags (``.bag``, format 2.0): an event source.

:class:`RosbagEventSource` streams the events of one topic of type
``dvs_msgs/EventArray`` (rpg_dvs_ros), ``prophesee_event_msgs/EventArray`` or
``event_camera_msgs/EventPacket``, in time order and bounded memory (one bag
chunk and one batch of about ``batch_events`` events at a time). Topic
choice, ``--topic``, the reorder buffer and the warnings follow the ROS 2
reader (:mod:`evperiscope.io.ros2`).

Modules: :mod:`.framing` (the event messages' ROS 1 serialization), :mod:`.bag`
(the bag's records, indexed or walked), :mod:`.reader` (the event source),
:mod:`.poses` (pose topics for ``run --attitude-topic`` and the ground truth).
"""

from __future__ import annotations

from .bag import BAG_MAGIC, open_bag
from .framing import (EVENT1_DTYPE, Ros1EventDecoder, check_definition, decode_event_array, event_array_layout,
                      parse_event_packet, parse_header)
from .poses import check_topic, is_ros1_bag, iter_poses, read_poses
from .reader import RosbagEventSource

__all__ = ["RosbagEventSource", "Ros1EventDecoder", "decode_event_array", "event_array_layout",
           "parse_event_packet", "parse_header", "check_definition", "open_bag", "EVENT1_DTYPE", "BAG_MAGIC",
           "is_ros1_bag", "iter_poses", "check_topic", "read_poses"]
