"""What the real-data sources do with a frame they cannot read: skip (count, log) or raise.

A bad frame is one with None / invalid labels (HO-3D failed frames, DexYCB joint_3d = -1), a corrupt
or truncated file, or a wrong-size image. Under on_bad_frame='skip' the source returns the transform
chain's skip marker (`sgf_jax.data.transforms.skip_marker`), which the pipeline counts and drops, and
counts the reason itself (`source.skipped`, per process, every time the frame is met); a warning
names each bad frame once per process (log_skips); under 'raise' the error propagates.
A pickle naming a forbidden class (UnsafePickleError) always raises: that is tampering, not noise.
"""
from __future__ import annotations

import collections
import logging

import numpy as np

from sgf_jax.io.files import DataFileError
from sgf_jax.io.images import ImageFormatError
from sgf_jax.io.pickles import PickleFormatError, UnsafePickleError

log = logging.getLogger(__name__)


class BadFrameError(DataFileError):
    """A frame whose labels or files cannot be used; `reason` is a short counter key."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


_READ_ERRORS = (BadFrameError, ImageFormatError, PickleFormatError, OSError, EOFError)


def skip_marker(frame_id: int, message: str, announced: bool = False) -> dict:
    """The transform chain's skip record (counted and dropped by the pipeline)."""
    from sgf_jax.data import transforms
    return transforms.skip_marker(frame_id, message, announced)


class BadFrames:
    """Applies the policy: `guard(read, frame_id, *args)` -> read(*args), or a skip marker."""

    def __init__(self, source_name: str, on_bad_frame: str = "skip", log_skips: bool = True):
        if on_bad_frame not in ("skip", "raise"):
            raise ValueError(f"{source_name}.on_bad_frame: expected 'skip' or 'raise', got {on_bad_frame!r}")
        self.source_name, self.on_bad_frame, self.log_skips = source_name, on_bad_frame, log_skips
        self.counts: collections.Counter = collections.Counter()
        self._logged: set[int] = set()  # frames already warned about (each epoch meets them again)

    def guard(self, read, frame_id: int, *args) -> dict:
        try:
            return read(*args)
        except UnsafePickleError:
            raise
        except _READ_ERRORS as e:
            if self.on_bad_frame == "raise":
                raise
            reason = getattr(e, "reason", type(e).__name__)
            self.counts[reason] += 1
            if self.log_skips and frame_id not in self._logged:
                self._logged.add(frame_id)
                log.warning("%s: skipping frame %d (%s; %d skipped so far in this process): %s",
                            self.source_name, frame_id, reason, sum(self.counts.values()), e)
            return skip_marker(np.int64(frame_id), f"{self.source_name}: {reason}: {e}",
                               announced=self.log_skips)
