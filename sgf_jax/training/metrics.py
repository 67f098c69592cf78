"""Metrics to WORKDIR/metrics.jsonl (one JSON object per line) and TensorBoard where importable."""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np


def _tb_writer(logdir: Path):
    """A TensorBoard SummaryWriter from tensorboardX or torch, else None (events are optional)."""
    for mod in ("tensorboardX", "torch.utils.tensorboard"):
        try:
            module = __import__(mod, fromlist=["SummaryWriter"])
            return module.SummaryWriter(str(logdir))
        except Exception:  # noqa: BLE001 - not installed or broken: JSON lines only
            continue
    return None


def _scalar(v: Any) -> float | int | str:
    if isinstance(v, str):
        return v
    a = np.asarray(v)
    if a.dtype.kind in "iu":
        return int(a)
    f = float(a)
    return f if math.isfinite(f) else str(f)


class MetricsWriter:
    """``write(step, {name: scalar}, split='train')``; only the writing process (index 0) writes."""

    def __init__(self, workdir: str | Path, enabled: bool = True):
        self.enabled = enabled
        self.path = Path(workdir) / "metrics.jsonl"
        self._tb = _tb_writer(Path(workdir) / "tensorboard") if enabled else None
        if enabled:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            _end_last_line(self.path)

    def write(self, step: int, metrics: Mapping[str, Any], split: str = "train") -> None:
        if not self.enabled:
            return
        record = {"step": int(step), "split": split, "time": round(time.time(), 3)}
        record.update({k: _scalar(v) for k, v in metrics.items()})
        try:
            with self.path.open("a") as f:
                f.write(json.dumps(record) + "\n")
        except OSError as err:  # a full disk: a write's error names no file
            if err.filename is None:
                raise OSError(err.errno, err.strerror, str(self.path)) from err
            raise
        if self._tb is not None:
            for k, v in record.items():
                if k not in ("step", "time", "split") and isinstance(v, (int, float)):
                    self._tb.add_scalar(f"{split}/{k}", v, step)
            self._tb.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def _end_last_line(path: Path) -> None:
    """A run killed inside a write can leave a last line without its newline: end it, so the
    resumed run's records start on lines of their own (read_metrics skips the fragment)."""
    try:
        with path.open("rb+") as f:
            if f.seek(0, 2) == 0:
                return
            f.seek(-1, 2)
            if f.read(1) != b"\n":
                f.write(b"\n")
    except FileNotFoundError:
        pass


def read_metrics(workdir: str | Path) -> list[dict]:
    """Every record of WORKDIR/metrics.jsonl; a line that does not parse (a write cut short) is
    skipped with a warning naming the file and line."""
    path = Path(workdir) / "metrics.jsonl"
    if not path.exists():
        return []
    records = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except ValueError:
            logging.getLogger(__name__).warning("%s line %d is not a whole record (a write cut "
                                                "short?): skipped", path, i)
    return records
