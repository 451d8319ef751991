"""Read and write rosbag2 bags stored as MCAP, and bare ``.mcap`` files.

Writing (:class:`BagWriter`) makes rosbag2's own layout with ``rosbags``' writer: a folder with
``metadata.yaml`` (version 9) and one MCAP file; CDR payloads; per channel the ``ros2msg``
schema (:func:`surfemb_ros.bag.types.schema`) and the offered QoS as rosbag2 writes it
(``offered_qos_profiles`` YAML in the channel metadata and in ``metadata.yaml``). ``ros2 bag
info`` / ``ros2 bag play`` and Foxglove open it. ``metadata.yaml`` is written on
:meth:`BagWriter.close` (also when a ``with`` block ends by an exception, Ctrl-C included).

Reading (:func:`open_bag`) takes:

* a rosbag2 folder (``metadata.yaml`` + storage files: MCAP or SQLite), through ``rosbags``;
* a bare ``.mcap`` file (rosbag2 or any other ROS 2 MCAP writer), through ``mcap``;
* with ``recover=True``, a rosbag2 folder without ``metadata.yaml`` whose MCAP file ends early
  (the writer was killed): every complete chunk before the cut is read (``mcap``'s stream
  reader), and :attr:`BagReader.note` says what was lost. Without ``recover`` such a folder is
  refused with a one-line error saying so.

Every problem with the file itself is a :class:`BagError` with a one-line message naming the
file (a truncated file, a folder that is not a bag, a corrupt record).
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from surfemb_core.errors import SurfEmbError
from surfemb_ros.bag import types as bag_types

log = logging.getLogger(__name__)

#: rosbag2's "infinite" duration in offered QoS profiles (Jazzy)
_INFINITE = (9223372036, 854775807)


class BagError(SurfEmbError):
    """A bag that cannot be read or written (the message names the file and the problem)."""


def qos_profile(kind: str = "reliable", depth: int = 10):
    """An offered QoS profile as rosbag2 records it.

    Args:
        kind: ``"reliable"`` (reliable, volatile), ``"sensor"`` (best effort, volatile: rclpy's
            ``qos_profile_sensor_data``) or ``"latched"`` (reliable, transient local).
        depth: history depth.

    Returns:
        ``rosbags.interfaces.Qos``.
    """
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    if kind not in ("reliable", "sensor", "latched"):
        raise BagError(f"unknown QoS kind {kind!r} (reliable, sensor, latched)")
    rel = QosReliability.BEST_EFFORT if kind == "sensor" else QosReliability.RELIABLE
    dur = QosDurability.TRANSIENT_LOCAL if kind == "latched" else QosDurability.VOLATILE
    inf = QosTime(*_INFINITE)
    return Qos(QosHistory.KEEP_LAST, int(depth), rel, dur, inf, inf, QosLiveliness.AUTOMATIC,
               inf, False)


class BagWriter:
    """Write a rosbag2 bag (MCAP storage, version 9) with ``rosbags``.

    Args:
        path: the bag folder to create (must not exist).
        custom_data: string key -> string value pairs for ``metadata.yaml``'s ``custom_data``.

    Example:
        >>> with BagWriter("out/bag") as w:                          # doctest: +SKIP
        ...     w.add_topic("/camera/image", "sensor_msgs/msg/Image", qos="sensor")
        ...     w.write("/camera/image", image_msg, stamp_ns)

    Raises:
        BagError: the folder exists or cannot be created.
    """

    def __init__(self, path: str | Path, custom_data: Mapping[str, str] | None = None):
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

        self.path = Path(path)
        try:
            self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            for k, v in (custom_data or {}).items():
                self._writer.set_custom_data(str(k), str(v))
            self._writer.open()
        except (WriterError, OSError) as err:
            raise BagError(f"cannot create bag {self.path}: {err}") from None
        self._conns: dict[str, object] = {}
        self._types: dict[str, str] = {}
        self.counts: dict[str, int] = {}
        self.closed = False

    def add_topic(self, topic: str, msgtype: str, qos: str | object = "reliable",
                  schema: tuple[str, str] | None = None) -> None:
        """Declare a topic (once per topic).

        Args:
            topic: topic name.
            msgtype: ``pkg/msg/Type``.
            qos: offered QoS: a kind for :func:`qos_profile`, or a ``rosbags`` ``Qos``.
            schema: (ros2msg text, RIHS01 hash); default :func:`bag_types.schema` of the type
                (give it to copy a channel of a type the typestore does not know).
        """
        msgtype = bag_types.normalise_type(msgtype)
        if topic in self._conns:
            if self._types[topic] != msgtype:
                raise BagError(f"{self.path}: topic {topic} declared as {self._types[topic]} "
                               f"and as {msgtype}")
            return
        text, digest = schema if schema is not None else bag_types.schema(msgtype)
        if not digest:  # a copied channel without a recorded hash (a bare MCAP file)
            try:
                digest = bag_types.schema(msgtype)[1]
            except bag_types.UnknownMessageType:
                digest = "RIHS01_" + "0" * 64
        profile = qos_profile(qos) if isinstance(qos, str) else qos
        self._conns[topic] = self._writer.add_connection(
            topic, msgtype, msgdef=text, rihs01=digest, offered_qos_profiles=[profile])
        self._types[topic] = msgtype
        self.counts[topic] = 0

    def has_topic(self, topic: str) -> bool:
        return topic in self._conns

    def write(self, topic: str, msg, stamp_ns: int) -> None:
        """Write one message (an rclpy message, or its CDR bytes) at log time ``stamp_ns``.

        A topic not declared yet is declared with the message's type and reliable QoS.
        """
        if isinstance(msg, (bytes, bytearray, memoryview)):
            if topic not in self._conns:
                raise BagError(f"{self.path}: raw bytes for undeclared topic {topic}")
            data = bytes(msg)
        else:
            if topic not in self._conns:
                self.add_topic(topic, bag_types.type_name(msg))
            data = bag_types.serialize(msg)
        self._writer.write(self._conns[topic], int(stamp_ns), data)
        self.counts[topic] += 1

    def flush(self) -> None:
        """End the current MCAP chunk and hand it to the OS, so that a killed process
        (SIGKILL) loses at most what was written after the last flush.

        ``rosbags``' MCAP writer keeps up to 1 MiB of messages in memory before it writes a
        chunk; this closes the pending chunk early (its ``close_chunk``, checked with rosbags
        0.11.9). A storage without that method is left as it is.
        """
        st = getattr(self._writer, "storage", None)
        chunk = getattr(st, "chunk", None)
        if st is None or not hasattr(st, "close_chunk") or chunk is None:
            return
        if chunk.bio.tell():
            st.close_chunk()
        st.bio.flush()

    def close(self) -> None:
        """Finish the MCAP file (summary, footer) and write ``metadata.yaml``."""
        if not self.closed:
            self.closed = True
            self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a bag.

    Attributes:
        name: topic name.
        msgtype: ``pkg/msg/Type``.
        count: messages.
        qos: offered QoS profiles as recorded (YAML text or "").
        schema: (ros2msg text, RIHS01 hash or "") as recorded.
    """

    name: str
    msgtype: str
    count: int
    qos: str = ""
    schema: tuple[str, str] = ("", "")


@dataclass(frozen=True)
class RawMessage:
    """One recorded message: topic, type, log time (ns) and CDR bytes."""

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


@dataclass
class BagReader:
    """A bag opened by :func:`open_bag`: its topics and (by :meth:`messages`) its messages.

    Attributes:
        path: the bag folder or ``.mcap`` file.
        kind: ``"rosbag2"``, ``"mcap"`` (a bare file) or ``"recovered"`` (a cut-off folder).
        topics: name -> TopicInfo.
        start_ns, end_ns: first and last log time (0, 0 when empty).
        custom_data: ``metadata.yaml``'s custom data (rosbag2 folders; {} otherwise).
        note: what recovery found ("" when the bag was complete).
    """

    path: Path
    kind: str
    topics: dict[str, TopicInfo]
    start_ns: int
    end_ns: int
    custom_data: dict[str, str] = field(default_factory=dict)
    note: str = ""
    _messages: list[RawMessage] | None = None

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) * 1e-9

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Messages in log-time order (of the given topics; all when None)."""
        want = None if topics is None else set(topics)
        if self._messages is not None:
            for m in self._messages:
                if want is None or m.topic in want:
                    yield m
            return
        yield from _rosbag2_messages(self.path, want)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def open_bag(path: str | Path, recover: bool = False) -> BagReader:
    """Open a rosbag2 folder or a bare ``.mcap`` file (see the module docstring).

    Args:
        path: bag folder or ``.mcap`` file.
        recover: read a folder without ``metadata.yaml`` (a killed writer) from its MCAP file.

    Raises:
        BagError: not a bag, truncated, corrupt (one line, naming the file).
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    if path.is_dir():
        if (path / "metadata.yaml").is_file():
            return _open_rosbag2(path)
        mcaps = sorted(path.glob("*.mcap"))
        if not mcaps:
            raise BagError(f"{path} is not a rosbag2 bag: no metadata.yaml and no .mcap file")
        if not recover:
            raise BagError(
                f"{path} has no metadata.yaml: its writer did not finish (killed?); "
                f"replaying into the same --out resumes it, or open it with recovery")
        return _open_mcap(mcaps[0], partial_ok=True, bag_dir=path)
    if path.suffix != ".mcap":
        raise BagError(f"{path}: not a bag (a rosbag2 folder or a .mcap file)")
    return _open_mcap(path, partial_ok=recover)


def _open_rosbag2(path: Path) -> BagReader:
    from rosbags.rosbag2 import Reader, ReaderError

    try:
        with Reader(path) as reader:
            topics = {}
            for conn in reader.connections:
                qos = ""
                ext = getattr(conn, "ext", None)
                if ext is not None and getattr(ext, "offered_qos_profiles", None):
                    qos = str([p._asdict() for p in ext.offered_qos_profiles])
                prev = topics.get(conn.topic)
                count = conn.msgcount + (prev.count if prev else 0)
                topics[conn.topic] = TopicInfo(conn.topic, conn.msgtype, count, qos,
                                               (conn.msgdef.data, conn.digest or ""))
            start = reader.start_time if reader.message_count else 0
            end = reader.end_time - 1 if reader.message_count else 0  # rosbags: last + 1
            custom = dict(reader.storage.metadata.custom or {})
    except (ReaderError, OSError, ValueError, KeyError, struct.error, EOFError) as err:
        raise BagError(f"cannot read bag {path}: {_one_line(err)} (truncated or corrupt "
                       "storage file?)") from None
    return BagReader(path, "rosbag2", topics, int(start), int(end), custom)


def _rosbag2_messages(path: Path, want: set[str] | None) -> Iterator[RawMessage]:
    from rosbags.rosbag2 import Reader, ReaderError

    try:
        with Reader(path) as reader:
            conns = [c for c in reader.connections if want is None or c.topic in want]
            if not conns:
                return
            for conn, t, data in reader.messages(connections=conns):
                yield RawMessage(conn.topic, conn.msgtype, int(t), bytes(data))
    except (ReaderError, OSError, ValueError, KeyError, struct.error, EOFError) as err:
        raise BagError(f"cannot read bag {path}: {_one_line(err)} (truncated or corrupt "
                       "storage file?)") from None


def _open_mcap(file: Path, partial_ok: bool, bag_dir: Path | None = None) -> BagReader:
    """Read an MCAP file record by record (``mcap``'s stream reader) into memory."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    msgs: list[RawMessage] = []
    complete = False
    cut = ""
    try:
        with open(file, "rb") as f:
            reader = StreamReader(f, record_size_limit=2**31)
            try:
                for rec in reader.records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message):
                        ch = channels.get(rec.channel_id)
                        if ch is None:
                            raise BagError(f"{file}: message on undeclared channel "
                                           f"{rec.channel_id}")
                        sc = schemas.get(ch.schema_id)
                        if ch.message_encoding != "cdr":
                            raise BagError(f"{file}: channel {ch.topic} is encoded as "
                                           f"{ch.message_encoding!r}, not ROS 2 CDR")
                        msgs.append(RawMessage(ch.topic, bag_types.normalise_type(
                            sc.name if sc is not None else "unknown/msg/Unknown"),
                            int(rec.log_time), bytes(rec.data)))
                    elif isinstance(rec, Footer):
                        complete = True
            except (McapError, struct.error, EOFError, ValueError) as err:
                cut = _one_line(err)
    except OSError as err:
        raise BagError(f"cannot read {file}: {err}") from None
    where = bag_dir or file
    if not complete:
        if not msgs and not channels:
            raise BagError(f"{file}: not an MCAP file or cut off before its first record "
                           f"({cut or 'no footer'})")
        if not partial_ok:
            raise BagError(f"{file} is truncated (ends inside a record: {cut or 'no footer'}); "
                           f"{len(msgs)} complete messages before the cut")
    note = "" if complete else (f"recovered {len(msgs)} complete messages of a cut-off MCAP "
                                f"file {file.name} (writer killed?)")
    if note:
        log.warning("%s: %s", where, note)
    msgs.sort(key=lambda m: m.log_time_ns)
    topics: dict[str, TopicInfo] = {}
    counts: dict[str, int] = {}
    for m in msgs:
        counts[m.topic] = counts.get(m.topic, 0) + 1
    for ch in channels.values():
        sc = schemas.get(ch.schema_id)
        msgtype = bag_types.normalise_type(sc.name) if sc is not None else "unknown/msg/Unknown"
        text = sc.data.decode("utf-8", "replace") if sc is not None else ""
        qos = ch.metadata.get("offered_qos_profiles", "")
        topics[ch.topic] = TopicInfo(ch.topic, msgtype, counts.get(ch.topic, 0), qos,
                                     (text, ""))
    start = msgs[0].log_time_ns if msgs else 0
    end = msgs[-1].log_time_ns if msgs else 0
    return BagReader(where, "mcap" if complete else "recovered", topics, start, end, {}, note,
                     msgs)
