"""Durable file writes: the one place where the project puts bytes on disk (and the check
that a path to read is a file, :func:`require_file`).

Every file the project writes goes through :func:`atomic_open` (or a helper built on it): the
content goes to a temporary file in the target's folder, which is flushed and ``fsync``-ed,
renamed over the target with ``os.replace`` and the folder is ``fsync``-ed too, so that after a
crash or a ``kill -9`` at any moment a reader finds either the old file or the complete new one,
never a mix. When the writer raises, the temporary file is removed and the target is untouched.
A process killed outright (SIGKILL, power loss) cannot clean up: it leaves a hidden
``.<name>.<random>.tmp`` beside the target, which no reader looks at.

JSON is written strictly: ``NaN`` and infinities are not JSON, so :func:`json_safe` turns them
into ``null`` (and numpy scalars and arrays, paths and tuples into their JSON equivalents) before
:func:`dumps_json` serialises with ``allow_nan=False``.

Example:
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> write_json(d / "scores.json", {"ar": float("nan"), "n": 3}).name
    'scores.json'
    >>> (d / "scores.json").read_text()
    '{\\n  "ar": null,\\n  "n": 3\\n}\\n'
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from surfemb_core.errors import MissingFileError, NotAFileError, ShapeError

__all__ = [
    "append_durable",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_text",
    "dumps_json",
    "fsync_dir",
    "json_safe",
    "require_file",
    "save_png",
    "write_json",
]

PathLike = str | os.PathLike


def require_file(path: PathLike, what: str = "file") -> Path:
    """``path`` as a ``Path`` when it is an existing file.

    Raises:
        MissingFileError: nothing at ``path`` ("<what> not found: <path>").
        NotAFileError: ``path`` is a folder ("<path> is a folder, not a <what>").
    """
    path = Path(path)
    if path.is_dir():
        raise NotAFileError(path, what)
    if not path.is_file():
        raise MissingFileError(path, what)
    return path


def fsync_dir(folder: PathLike) -> None:
    """``fsync`` a folder, so that a rename or a new file inside it survives a crash.

    Silently does nothing where folders cannot be opened (some platforms and file systems).
    """
    try:
        fd = os.open(os.fspath(folder), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: PathLike, mode: str = "wb", encoding: str | None = None,
                newline: str | None = None) -> Iterator[IO]:
    """Open a temporary file that replaces ``path`` when the ``with`` block ends without error.

    The parent folder is created when missing. On success: flush, ``fsync`` of the file,
    ``os.replace`` onto ``path``, ``fsync`` of the folder. On an exception inside the block
    (or while finishing), the temporary file is removed, ``path`` keeps its old content, and
    the exception propagates.

    Args:
        path: the target file.
        mode: ``"wb"`` (bytes) or ``"w"`` (text).
        encoding: text encoding for ``"w"`` (default UTF-8).
        newline: passed to ``open`` for text mode (``""`` for the csv module).

    Yields:
        The open temporary file.

    Raises:
        ValueError: ``mode`` is not ``"w"`` or ``"wb"``.
        OSError: the folder cannot be created or written (the message names the path).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        if mode == "w":
            f = os.fdopen(fd, "w", encoding=encoding or "utf-8", newline=newline)
        else:
            f = os.fdopen(fd, "wb")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically and durably (see :func:`atomic_open`).

    Returns:
        ``path`` as a ``Path``.
    """
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically and durably (see :func:`atomic_open`)."""
    return atomic_write_bytes(path, text.encode(encoding))


def append_durable(path: PathLike, text: str) -> None:
    """Append ``text`` to a log file in one ``write`` and ``fsync`` it (creating it if needed).

    For append-only logs whose readers tolerate a torn last line (the evaluation's results log
    re-validates its lines on resume); every other file is replaced with :func:`atomic_open`.
    """
    path = Path(path)
    new = not path.exists()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        view = memoryview(text.encode("utf-8"))
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)
    if new:
        fsync_dir(path.parent)


def json_safe(obj: Any) -> Any:
    """A JSON-serialisable copy of ``obj``: non-finite floats become ``None`` (``null``).

    Numpy scalars and arrays become Python numbers and lists, tuples become lists, paths become
    strings, mapping keys become strings; anything else is returned as is (``json`` raises on
    it later).
    """
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def dumps_json(obj: Any, indent: int | None = 2, sort_keys: bool = False) -> str:
    """Strict JSON text of ``obj`` after :func:`json_safe` (never ``NaN``), newline-terminated
    when ``indent`` is given."""
    text = json.dumps(json_safe(obj), indent=indent, sort_keys=sort_keys, allow_nan=False)
    return text + "\n" if indent is not None else text


def write_json(path: PathLike, obj: Any, indent: int | None = 2, sort_keys: bool = False) -> Path:
    """Write ``obj`` as strict JSON (:func:`dumps_json`), atomically. Returns the path.

    The text is built before anything is opened, so a value that cannot be serialised raises
    ``TypeError`` and leaves the file as it was.
    """
    return atomic_write_text(path, dumps_json(obj, indent=indent, sort_keys=sort_keys))


def save_png(path: PathLike, image: np.ndarray) -> Path:
    """Write a picture as PNG, atomically (creates the folder).

    Args:
        path: the target; its extension must be ``.png``.
        image: (H, W, 3) uint8 RGB, (H, W, 4) uint8 RGBA, or (H, W) uint8 / uint16 grey.

    Returns:
        ``path`` as a ``Path``.

    Raises:
        ShapeError: wrong shape, dtype or extension, or the image cannot be encoded.
        OSError: the file cannot be written (the message names the path).
    """
    import cv2

    path = Path(path)
    img = np.asarray(image)
    if path.suffix.lower() != ".png":
        raise ShapeError(f"save_png writes .png files, got {path}")
    grey = img.ndim == 2 and img.dtype in (np.uint8, np.uint16)
    colour = img.ndim == 3 and img.shape[2] in (3, 4) and img.dtype == np.uint8
    if not (grey or colour):
        raise ShapeError(f"save_png needs (H, W, 3|4) uint8 RGB(A) or (H, W) uint8/uint16, got "
                         f"{img.shape} {img.dtype}")
    if img.size == 0:
        raise ShapeError(f"cannot write an empty image {img.shape} to {path}")
    if colour:
        img = cv2.cvtColor(np.ascontiguousarray(img),
                           cv2.COLOR_RGB2BGR if img.shape[2] == 3 else cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise ShapeError(f"cv2 could not encode an image of shape {img.shape} as PNG ({path})")
    return atomic_write_bytes(path, buf.tobytes())
