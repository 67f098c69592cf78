"""Whole-file writes that a killed process cannot leave half done; the error a bad data file
raises."""

from __future__ import annotations

import os
from pathlib import Path


class DataFileError(ValueError):
    """A data file (a depth image, a pickle, a list, a YAML, a mesh) is missing, unreadable,
    corrupt or holds the wrong fields; the message names the file. Not a setting's fault, so
    callers that report bad settings let it through as it is."""


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and one rename:
    readers see the old file or the new one, never part of it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
