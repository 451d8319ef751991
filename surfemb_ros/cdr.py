"""Reading the node's four input messages straight from their serialised (CDR) bytes, and
writing its ``~/detections`` as such (:class:`Writer`).

The node subscribes to its inputs with ``raw=True``: rclpy then hands over the serialised
message instead of building a Python message object field by field, which for a
``Detection2DArray`` (every detection with its header, hypotheses, a 6 x 6 covariance and a
box) and a ``CameraInfo`` costs far more than the node's own conversion. This module reads
just the fields the node uses into small view objects **with the same attribute names as the
messages**, so :mod:`surfemb_ros.conversions` and the synchroniser take either; the image
data stays a zero-copy ``memoryview`` of the received bytes.

Format: a 4-byte encapsulation header, then plain CDR (XCDR1) in little or big endian, as the
ROS 2 middlewares of Jazzy write ROS messages (alignment relative to the payload start,
8 bytes for float64). Anything else (another encapsulation, truncated or inconsistent bytes)
raises :class:`CdrError`, and the node falls back to rclpy's own deserialisation
(:func:`read_input`), so no message is ever misread silently.

Shapes and units are those of the messages (see :mod:`surfemb_ros.conversions`).
"""

from __future__ import annotations

import struct

import numpy as np

from surfemb_core.errors import SurfEmbError

__all__ = ["CdrError", "Writer", "read_camera_info", "read_detections", "read_image",
           "read_input"]


class CdrError(SurfEmbError, ValueError):
    """The bytes are not a plain-CDR message of the expected type (the text says where)."""


class Stamp:
    """``builtin_interfaces/Time``: ``sec`` (int), ``nanosec`` (int)."""

    __slots__ = ("sec", "nanosec")

    def __init__(self, sec: int, nanosec: int):
        self.sec, self.nanosec = sec, nanosec


class HeaderView:
    """``std_msgs/Header``: ``stamp`` (:class:`Stamp`), ``frame_id`` (str)."""

    __slots__ = ("stamp", "frame_id")

    def __init__(self, stamp: Stamp, frame_id: str):
        self.stamp, self.frame_id = stamp, frame_id


class ImageView:
    """``sensor_msgs/Image``; ``data`` is a read-only ``memoryview`` of the received bytes."""

    __slots__ = ("header", "height", "width", "encoding", "is_bigendian", "step", "data")

    def __init__(self, header, height, width, encoding, is_bigendian, step, data):
        self.header, self.height, self.width = header, height, width
        self.encoding, self.is_bigendian, self.step, self.data = (encoding, is_bigendian, step,
                                                                  data)


class CameraInfoView:
    """``sensor_msgs/CameraInfo``: header, height, width, distortion_model, ``d`` (n,),
    ``k`` (9,), ``r`` (9,), ``p`` (12,) float64 (row-major), binning and roi not kept."""

    __slots__ = ("header", "height", "width", "distortion_model", "d", "k", "r", "p")

    def __init__(self, header, height, width, distortion_model, d, k, r, p):
        self.header, self.height, self.width = header, height, width
        self.distortion_model, self.d, self.k, self.r, self.p = distortion_model, d, k, r, p


class _Obj:
    """A bag of attributes (nested parts of a detection)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


class Detection2DArrayView:
    """``vision_msgs/Detection2DArray``: ``header`` and ``detections``, each with ``header``,
    ``id``, ``results[]`` (``hypothesis.class_id``, ``hypothesis.score``; the hypotheses'
    poses are skipped) and ``bbox`` (``center.position.x / y``, ``center.theta``,
    ``size_x``, ``size_y``), pixels."""

    __slots__ = ("header", "detections")

    def __init__(self, header, detections):
        self.header, self.detections = header, detections


_STRUCTS = {e: {k: struct.Struct(e + k) for k in ("I", "i", "d", "iI", "5d")} for e in "<>"}


class _Reader:
    """Plain CDR reader over ``data`` (payload after the encapsulation header)."""

    __slots__ = ("buf", "pos", "end", "e", "s")

    def __init__(self, data: bytes | memoryview):
        mv = memoryview(data)
        if mv.ndim != 1 or mv.itemsize != 1:
            mv = mv.cast("B")
        if len(mv) < 4:
            raise CdrError(f"{len(mv)} bytes: shorter than the encapsulation header")
        kind = bytes(mv[:2])
        if kind == b"\x00\x01":
            self.e = "<"
        elif kind == b"\x00\x00":
            self.e = ">"
        else:
            raise CdrError(f"encapsulation {kind.hex()} is not plain CDR (00 00 / 00 01)")
        self.buf, self.pos, self.end = mv[4:], 0, len(mv) - 4
        self.s = _STRUCTS[self.e]

    def _take(self, n: int, align: int) -> int:
        p = self.pos
        if align > 1:
            p += -p % align
        if p + n > self.end:
            raise CdrError(f"truncated: {n} bytes needed at offset {p} of {self.end}")
        self.pos = p + n
        return p

    def unpack(self, fmt: str, n: int, align: int) -> tuple:
        return self.s[fmt].unpack_from(self.buf, self._take(n, align))

    def uint32(self) -> int:
        return self.s["I"].unpack_from(self.buf, self._take(4, 4))[0]

    def uint8(self) -> int:
        return self.buf[self._take(1, 1)]

    def float64s(self, n: int) -> np.ndarray:
        p = self._take(8 * n, 8 if n else 1)
        return np.frombuffer(self.buf, dtype=np.dtype(self.e + "f8"), count=n,
                             offset=p).astype(np.float64)

    def skip(self, n: int, align: int) -> None:
        self._take(n, align)

    def string(self) -> str:
        n = self.uint32()
        if n == 0:
            return ""
        p = self._take(n, 1)
        raw = bytes(self.buf[p:p + n])
        if raw[-1:] != b"\x00":
            raise CdrError(f"string of {n} bytes at offset {p} is not NUL-terminated")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as err:
            raise CdrError(f"string at offset {p} is not UTF-8 ({err})") from None

    def count(self, min_size: int) -> int:
        """A sequence length, checked against the bytes left (``min_size`` bytes each)."""
        n = self.uint32()
        if n * min_size > self.end - self.pos:
            raise CdrError(f"sequence of {n} elements does not fit the {self.end - self.pos} "
                           "bytes left")
        return n

    def header(self) -> HeaderView:
        sec, nanosec = self.unpack("iI", 8, 4)
        return HeaderView(Stamp(sec, nanosec), self.string())


def read_image(data: bytes | memoryview) -> ImageView:
    """A serialised ``sensor_msgs/Image`` as an :class:`ImageView` (data not copied)."""
    r = _Reader(data)
    header = r.header()
    height, width = r.uint32(), r.uint32()
    encoding = r.string()
    big = r.uint8()
    step = r.uint32()
    n = r.count(1)
    p = r._take(n, 1)
    return ImageView(header, height, width, encoding, big, step, r.buf[p:p + n].toreadonly())


def read_camera_info(data: bytes | memoryview) -> CameraInfoView:
    """A serialised ``sensor_msgs/CameraInfo`` as a :class:`CameraInfoView`."""
    r = _Reader(data)
    header = r.header()
    height, width = r.uint32(), r.uint32()
    model = r.string()
    d = r.float64s(r.count(8))
    krp = r.float64s(30)  # k[9], r[9], p[12]: contiguous float64
    k, rr, p = krp[:9], krp[9:18], krp[18:]
    r.skip(4 * 6 + 1, 4)  # binning_x, binning_y, roi (4 x uint32, bool): present, not used
    return CameraInfoView(header, height, width, model, d, k, rr, p)


def read_detections(data: bytes | memoryview) -> Detection2DArrayView:
    """A serialised ``vision_msgs/Detection2DArray`` as a :class:`Detection2DArrayView`."""
    r = _Reader(data)
    header = r.header()
    dets = []
    for _ in range(r.count(4 + 4 + 4 + 4 + 40 + 4)):
        dh = r.header()
        results = []
        for _ in range(r.count(4 + 8 + 56 + 288)):
            cid = r.string()
            score = r.unpack("d", 8, 8)[0]
            r.skip(8 * (7 + 36), 8)  # the hypothesis' pose with covariance: not used
            results.append(_Obj(hypothesis=_Obj(class_id=cid, score=score)))
        x, y, theta, sx, sy = r.unpack("5d", 40, 8)
        bbox = _Obj(center=_Obj(position=_Obj(x=x, y=y), theta=theta), size_x=sx, size_y=sy)
        dets.append(_Obj(header=dh, results=results, bbox=bbox, id=r.string()))
    return Detection2DArrayView(header, dets)


class Writer:
    """Plain CDR (little endian, encapsulation 00 01) writer of a message, field by field in
    declaration order; padding bytes are zero."""

    __slots__ = ("buf",)

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")

    def _align(self, n: int) -> None:
        pad = -(len(self.buf) - 4) % n
        if pad:
            self.buf += bytes(pad)

    def uint32(self, v: int) -> None:
        self._align(4)
        self.buf += _STRUCTS["<"]["I"].pack(v)

    def string(self, s: str) -> None:
        b = s.encode("utf-8")
        self.uint32(len(b) + 1)
        self.buf += b
        self.buf += b"\x00"

    def header(self, h) -> None:
        """A ``std_msgs/Header`` (or view)."""
        self._align(4)
        self.buf += _STRUCTS["<"]["iI"].pack(h.stamp.sec, h.stamp.nanosec)
        self.string(h.frame_id)

    def float64s(self, values) -> None:
        """Consecutive float64 fields (a tuple of floats)."""
        self._align(8)
        self.buf += struct.pack(f"<{len(values)}d", *values)

    def float64_array(self, arr: np.ndarray) -> None:
        """A fixed-size ``float64[N]`` field."""
        self._align(8)
        self.buf += np.ascontiguousarray(arr, dtype="<f8").tobytes()

    def getvalue(self) -> bytes:
        return bytes(self.buf)


_READERS = {"image": read_image, "depth": read_image, "camera_info": read_camera_info,
            "detections": read_detections}


def read_input(topic: str, data, msg_type):
    """The node's input ``topic`` (image, depth, camera_info, detections) from its serialised
    bytes: a view object, or, when the fast reader refuses the bytes (:class:`CdrError`),
    the message deserialised by rclpy (``msg_type``). Raises whatever rclpy raises for bytes
    that are no message of that type at all."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        return data  # already a message (a typed subscription, or a test calling directly)
    try:
        return _READERS[topic](data)
    except CdrError:
        from rclpy.serialization import deserialize_message

        return deserialize_message(bytes(data), msg_type)
