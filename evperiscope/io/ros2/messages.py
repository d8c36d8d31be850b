"""ROS 2 message definitions we read and write, and a rosbags typestore that knows them.

Standard messages (``std_msgs``, ``geometry_msgs``, ``nav_msgs``,
``sensor_msgs``) come from rosbags' ROS 2 Humble store; the event camera
messages (``dv_ros2_msgs``, ``dvs_msgs``, ``prophesee_event_msgs``,
``event_camera_msgs``) are registered here from their ``.msg`` text.

:func:`schema_text` gives the ``ros2msg`` schema MCAP stores: the main
definition, then every dependency after a line of 80 ``=`` and
``MSG: pkg/Type``.
"""

from __future__ import annotations

import functools

EVENT_ARRAY_PACKAGES = ("dv_ros2_msgs", "dvs_msgs", "prophesee_event_msgs")
EVENT_ARRAY_TYPES = tuple(f"{p}/msg/EventArray" for p in EVENT_ARRAY_PACKAGES)
EVENT_PACKET_TYPE = "event_camera_msgs/msg/EventPacket"
EVENT_TYPES = EVENT_ARRAY_TYPES + (EVENT_PACKET_TYPE,)

_EVENT_MSG = """uint16 x
uint16 y
builtin_interfaces/Time ts
bool polarity
"""

_EVENT_ARRAY_MSG = """std_msgs/Header header
uint32 height
uint32 width
{pkg}/Event[] events
"""

_EVENT_PACKET_MSG = """std_msgs/Header header
uint32 height
uint32 width
uint64 seq
uint64 time_base
string encoding
bool is_bigendian
uint8[] events
"""


def normalize_type(name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


def custom_msg_texts() -> dict[str, str]:
    """``pkg/msg/Type`` -> ``.msg`` text of every event message we know."""
    out: dict[str, str] = {}
    for pkg in EVENT_ARRAY_PACKAGES:
        out[f"{pkg}/msg/Event"] = _EVENT_MSG
        out[f"{pkg}/msg/EventArray"] = _EVENT_ARRAY_MSG.format(pkg=pkg)
    out[EVENT_PACKET_TYPE] = _EVENT_PACKET_MSG
    return out


@functools.lru_cache(maxsize=1)
def typestore():
    """A rosbags typestore (ROS 2 Humble) with the event camera messages registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict = {}
    for name, text in custom_msg_texts().items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    return store


@functools.lru_cache(maxsize=None)
def schema_text(msgtype: str) -> str:
    """The ``ros2msg`` schema text MCAP stores for ``msgtype``."""
    text, _ = typestore().generate_msgdef(normalize_type(msgtype), ros_version=2)
    return text


__all__ = ["EVENT_ARRAY_TYPES", "EVENT_PACKET_TYPE", "EVENT_TYPES", "normalize_type", "custom_msg_texts",
           "typestore", "schema_text"]
