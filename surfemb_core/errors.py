"""Typed exceptions of the SurfEmb core.

Every input check in the project raises one of these, with a message that names the file, the
field and the offending value, so that a user can act on it without reading the code.
``assert`` is kept for internal invariants only.
"""

from __future__ import annotations

from pathlib import Path


class SurfEmbError(Exception):
    """Base class of every error raised on purpose by ``surfemb_core``."""


class ConfigError(SurfEmbError, ValueError):
    """A configuration value is out of range or of the wrong type (names field and value)."""


class ShapeError(SurfEmbError, ValueError):
    """A tensor or array argument has the wrong shape, dtype or non-finite values."""


class MissingFileError(SurfEmbError, FileNotFoundError):
    """A file or folder the caller named does not exist."""

    def __init__(self, path: str | Path, what: str = "file"):
        self.path = Path(path)
        super().__init__(f"{what} not found: {self.path}")


class NotAFileError(SurfEmbError, IsADirectoryError):
    """A path the caller named as a file is a folder."""

    def __init__(self, path: str | Path, what: str = "file"):
        self.path = Path(path)
        super().__init__(f"{self.path} is a folder, not a {what}")


class MalformedFileError(SurfEmbError, ValueError):
    """A file exists but its content cannot be used (bad JSON, missing field, bad value).

    Attributes:
        path: the file.
        field: the offending field (for example ``"12/cam_K"``), or None.
        value: the offending value, or None when there is none to show (for example bad JSON).
    """

    _NO_VALUE = object()

    def __init__(
        self, path: str | Path, detail: str, field: str | None = None, value: object = _NO_VALUE
    ):
        self.path = Path(path)
        self.field = field
        self.value = None if value is MalformedFileError._NO_VALUE else value
        where = f"{self.path}" + (f", field '{field}'" if field else "")
        shown = ""
        if value is not MalformedFileError._NO_VALUE:
            text = repr(value)
            shown = f" (value: {text if len(text) <= 200 else text[:197] + '...'})"
        super().__init__(f"{where}: {detail}{shown}")


class MeshError(SurfEmbError, ValueError):
    """A mesh cannot be used as an object model (no faces, unknown units, unreadable)."""


class DegenerateBoxError(SurfEmbError, ValueError):
    """A 2D box has zero or negative extent, or non-finite corners (the message names the box)."""


class DepthRangeError(SurfEmbError, ValueError):
    """A depth image cannot be stored with the chosen ``depth_scale`` (overflow or negative)."""


class IntrinsicsError(SurfEmbError, ValueError):
    """A camera matrix K is not a usable 3x3 pinhole matrix (singular, non-finite, wrong shape)."""


class CheckpointError(SurfEmbError, ValueError):
    """A checkpoint cannot be loaded: unsafe content, wrong layout, or a spec mismatch."""


class RenderError(SurfEmbError, RuntimeError):
    """The OpenGL renderer could not be created or failed to render."""
