"""Errors raised by comms. Each subclasses a builtin so callers can catch broadly.

Every ``DecodeError`` carries a short ``reason`` code; the input store counts rejections
per key and reason (``"cdr"``, ``"nonfinite"``, ``"cloud_size"``, ...).
"""

from __future__ import annotations


class CommsError(RuntimeError):
    """Base class for comms failures that are not bad input (sessions, bags)."""


class SessionError(CommsError):
    """A zenoh session could not be configured or opened."""


class BagError(CommsError):
    """A rosbag2 bag could not be read or written."""


class DecodeError(ValueError):
    """A payload was rejected. ``reason`` is a short code used in counters and logs."""

    reason = "invalid"

    def __init__(self, message: str, reason: str | None = None) -> None:
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class MalformedCdr(DecodeError):
    """Truncated, oversized or wrong-type CDR bytes."""

    reason = "cdr"


class NonFiniteValue(DecodeError):
    """A NaN or inf in a position, orientation, stamp or point."""

    reason = "nonfinite"


class CloudSizeError(DecodeError):
    """A cloud is empty or has more points than the configured limit."""

    reason = "cloud_size"


class CloudFieldError(DecodeError):
    """A PointCloud2 misses x/y/z/rgb, has them mistyped, or its layout is inconsistent."""

    reason = "cloud_fields"


class QuaternionError(DecodeError):
    """An orientation quaternion is not unit length (beyond the configured tolerance)."""

    reason = "quaternion"


class FrameError(DecodeError):
    """``header.frame_id`` is not the expected frame."""

    reason = "frame_id"


class StampError(DecodeError):
    """A stamp lies in the future (``stamp_future``) or is older than the latest accepted
    one (``stamp_order``)."""

    reason = "stamp"
