"""Message types by name: rclpy classes for (de)serialisation, rosbag2 schemas for the container.

A type name is rosbag2's ``pkg/msg/Type`` (``sensor_msgs/msg/Image``). Two views of a type:

* :func:`message_class`: the rclpy (rosidl) Python class, imported from ``pkg.msg``; payloads
  are CDR bytes made and read by ``rclpy.serialization``.
* :func:`schema`: what rosbag2 stores with a channel: the ``ros2msg`` schema text (the type's
  .msg definition followed, per nested type, by a line of 80 ``=`` and ``MSG: pkg/Type`` and
  that type's definition) and the RIHS01 type hash. Both come from ``rosbags``' typestore of
  ROS 2 Jazzy, with the interface packages of this repository (``interfaces/*/msg/*.msg``,
  e.g. vision_msgs) registered from their .msg files, so the schema is the one a real ROS graph
  would record.
"""

from __future__ import annotations

import importlib
from functools import cache, lru_cache
from pathlib import Path

from surfemb_core.errors import ConfigError


class UnknownMessageType(ConfigError):
    """A message type that neither rclpy nor the typestore knows."""


def interfaces_dir() -> Path:
    """The repository's ``interfaces/`` folder (interface packages as .msg files)."""
    return Path(__file__).resolve().parents[2] / "interfaces"


@lru_cache(maxsize=1)
def typestore():
    """rosbags typestore: ROS 2 Jazzy plus every package under :func:`interfaces_dir`."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    extra: dict = {}
    for msg in sorted(interfaces_dir().glob("*/msg/*.msg")):
        pkg = msg.parent.parent.name
        extra.update(get_types_from_msg(msg.read_text(encoding="utf-8"),
                                        f"{pkg}/msg/{msg.stem}"))
    if extra:
        store.register(extra)
    return store


def normalise_type(msgtype: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type``."""
    parts = msgtype.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise UnknownMessageType(f"not a ROS message type name: {msgtype!r}")
    return "/".join(parts)


@cache
def message_class(msgtype: str):
    """The rclpy message class of ``pkg/msg/Type``.

    Raises:
        UnknownMessageType: no installed Python package provides the type.
    """
    pkg, sub, name = normalise_type(msgtype).split("/")
    try:
        module = importlib.import_module(f"{pkg}.{sub}")
        return getattr(module, name)
    except (ImportError, AttributeError):
        raise UnknownMessageType(
            f"unknown message type {msgtype!r}: no Python package {pkg}.{sub} with {name} "
            "is installed (build its interface package, as scripts/setup.sh does for "
            "vision_msgs)") from None


def type_name(msg) -> str:
    """``pkg/msg/Type`` of an rclpy message instance or class."""
    cls = msg if isinstance(msg, type) else type(msg)
    module = cls.__module__.split(".")  # e.g. sensor_msgs.msg._image
    return f"{module[0]}/{module[1]}/{cls.__name__}"


@cache
def schema(msgtype: str) -> tuple[str, str]:
    """(ros2msg schema text, RIHS01 hash) of a type, as rosbag2 records them.

    Raises:
        UnknownMessageType: the typestore does not know the type.
    """
    t = normalise_type(msgtype)
    store = typestore()
    if t not in store.fielddefs:
        raise UnknownMessageType(f"no message definition of {t!r} (known: ROS 2 Jazzy and "
                                 f"{interfaces_dir()})")
    text, _ = store.generate_msgdef(t, ros_version=2)
    return text, store.hash_rihs01(t)


def serialize(msg) -> bytes:
    """CDR bytes of an rclpy message."""
    from rclpy.serialization import serialize_message

    return serialize_message(msg)


def deserialize(data: bytes, msgtype: str):
    """An rclpy message of type ``msgtype`` from CDR bytes.

    Raises:
        UnknownMessageType: the type is not installed.
        ValueError: the bytes do not decode as that type (truncated or wrong type).
    """
    from rclpy.serialization import deserialize_message

    return deserialize_message(bytes(data), message_class(msgtype))
