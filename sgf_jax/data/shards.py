"""ArrayRecord shards of crop records: a safe byte format, a writer, and the shard directory layout.

Layout of a shard directory:
  meta.json                   {format, source, split, num_records, cube_mm, center, shards: [...], ...}
  faces.npz                   hand_faces, obj_faces (shared by every record)
  data-00000-of-000NN.array_record, ...

Record format (no pickle: a shard from elsewhere cannot run code): b'SGF1', a uint32 header length,
a JSON header {name: [dtype, shape, offset, nbytes]} (str values as {"str": ...}), then the raw
array bytes. `deserialize(serialize(d))` gives arrays equal bit for bit, with dtypes and shapes kept.
"""
from __future__ import annotations

import json
import math
import os
import pathlib
import struct

import numpy as np

from sgf_jax.io.files import DataFileError, atomic_write, disk_full_reason, write_text_atomic

MAGIC = b"SGF1"
FORMAT = "sgf_jax.crop.v1"


def serialize(record: dict) -> bytes:
    """Dict of numpy arrays / scalars / str -> bytes."""
    header, chunks, offset = {}, [], 0
    for name, value in record.items():
        if isinstance(value, str):
            header[name] = {"str": value}
            continue
        a = np.asarray(value)  # (ascontiguousarray would make 0-d arrays 1-d)
        if a.dtype == object:
            raise TypeError(f"serialize: field {name!r} has dtype object; only numeric arrays and str")
        header[name] = [a.dtype.str, list(a.shape), offset, a.nbytes]
        chunks.append(a.tobytes(order="C"))
        offset += a.nbytes
    head = json.dumps(header, separators=(",", ":")).encode()
    return b"".join([MAGIC, struct.pack("<I", len(head)), head] + chunks)


def deserialize(data: bytes) -> dict:
    """The inverse of `serialize` (arrays are read-only views of `data`)."""
    if data[:4] != MAGIC:
        raise ValueError(f"deserialize: not an sgf_jax record (magic {bytes(data[:4])!r}, expected {MAGIC!r})")
    (n,) = struct.unpack("<I", data[4:8])
    header = json.loads(data[8:8 + n])
    base, out = 8 + n, {}
    for name, spec in header.items():
        if isinstance(spec, dict):
            out[name] = spec["str"]
            continue
        dtype, shape, offset, nbytes = spec
        a = np.frombuffer(data, dtype=np.dtype(dtype), count=math.prod(shape),
                          offset=base + offset)
        out[name] = a.reshape(shape) if shape else a.reshape(())[()]
    return out


def shard_names(num_shards: int) -> list[str]:
    return [f"data-{i:05d}-of-{num_shards:05d}.array_record" for i in range(num_shards)]


class ShardWriteError(RuntimeError):
    """The shards could not be written (a full disk, a quota): the message names the folder, the
    file, the OS's reason and about how much room all the records take. The folder holds no
    meta.json, so nothing reads the part written; the same command goes on after its last
    complete shard (progress.json)."""


class PrepareMismatchError(ValueError):
    """A folder holds a prepare stopped part-way (progress.json) with other settings than the
    ones asked for now: the message names the settings that differ."""


PROGRESS = "progress.json"


def prepare_settings(meta: dict, cfg, num_frames: int, records_per_shard: int) -> dict:
    """What a part-written folder must have been prepared with to be resumed: the caller's meta
    (source, split, the source's settings), the crop settings, the frame count and the shard
    size, as JSON values."""
    import dataclasses
    return json.loads(json.dumps({"meta": meta, "crop": dataclasses.asdict(cfg), "num_frames": int(num_frames),
                                  "records_per_shard": int(records_per_shard), "format": FORMAT},
                                 default=str))


def read_progress(out_dir, settings: dict) -> dict | None:
    """out_dir's progress.json ({frames_read, shards_done, counts}) when it was written with
    ``settings`` and its shards are there; None when the folder holds none (a fresh start);
    PrepareMismatchError when its settings differ."""
    path = pathlib.Path(out_dir) / PROGRESS
    try:
        saved = json.loads(path.read_text())
        keep = {k: saved[k] for k in ("frames_read", "shards_done", "counts")}
        theirs = saved["settings"]
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise DataFileError(f"{path}: unreadable ({err}); remove it to prepare {out_dir} from the start") from None
    if theirs != settings:
        differs = sorted(_differences(theirs, settings))
        raise PrepareMismatchError(
            f"{out_dir} holds a prepare stopped part-way with other settings ({', '.join(differs)} "
            f"differ): run it with its settings to finish it, or remove the folder (or pick another "
            f"--out) to prepare these")
    names = shard_names(-(-settings["num_frames"] // settings["records_per_shard"]))[:keep["shards_done"]]
    missing = [n for n in names if not (pathlib.Path(out_dir) / n).is_file()]
    if missing:
        raise DataFileError(f"{path} lists {keep['shards_done']} complete shards but {missing[0]} is "
                            f"missing: remove {path} to prepare {out_dir} from the start")
    return keep


def _differences(a, b, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in _differences(a.get(k), b.get(k), f"{prefix}{k}.")]
    return [] if a == b else [prefix.rstrip(".")]


def write_progress(out_dir, settings: dict, frames_read: int, shards_done: int, counts: dict) -> None:
    write_text_atomic(pathlib.Path(out_dir) / PROGRESS, json.dumps(
        {"settings": settings, "frames_read": int(frames_read), "shards_done": int(shards_done),
         "counts": counts}, indent=1))


def remove_progress(out_dir) -> None:
    (pathlib.Path(out_dir) / PROGRESS).unlink(missing_ok=True)


class ShardWriter:
    """Writes records in order, `records_per_shard` per file; then `close(meta, faces...)`.
    A write that fails raises ShardWriteError.

    Usage: with ShardWriter(out_dir, num_records, records_per_shard) as w: w.write(record_dict).
    ``shards_done``: the first shards are there already, complete (a resumed prepare): writing
    starts with the next one.
    """

    def __init__(self, out_dir, num_records: int, records_per_shard: int = 1000, shards_done: int = 0):
        from array_record.python.array_record_module import ArrayRecordWriter
        self._writer_cls = ArrayRecordWriter
        self.out = pathlib.Path(out_dir)
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as err:  # a full disk, a read-only or odd filesystem (/proc)
            raise ShardWriteError(f"{self.out}: cannot make the folder ({err.strerror})") from err
        if (self.out / "meta.json").exists():
            raise FileExistsError(f"{self.out}/meta.json exists: refusing to overwrite a shard directory")
        self.num_shards = max(1, -(-int(num_records) // int(records_per_shard)))
        self.per_shard = int(records_per_shard)
        self.names = shard_names(self.num_shards)
        self.count, self._writer = int(shards_done) * self.per_shard, None
        self._bytes = sum((self.out / name).stat().st_size for name in self.names[:int(shards_done)])
        self.num_records = int(num_records)

    def write(self, record: dict) -> bool:
        """Add one record; True when it completed a shard (its file closed and whole)."""
        shard = self.count // self.per_shard
        if shard >= self.num_shards:
            raise ValueError(f"ShardWriter: more records than the {self.num_shards * self.per_shard} planned")
        data = serialize(record)
        try:
            if self._writer is None:  # the shard's first record
                # group_size:1 = every record its own chunk: fast random access for the sampler;
                # uncompressed: the int16 points and float meshes do not compress (same file size), and
                # read + decode fell from 0.34 to 0.085 ms per record (benchmarks/data.py).
                self._writer = self._writer_cls(str(self.out / self.names[shard]), "group_size:1,uncompressed")
            self._writer.write(data)
            self.count += 1
            self._bytes += len(data)
            if self.count % self.per_shard == 0:
                self._close_writer()
                return True
        except (RuntimeError, OSError) as err:  # array_record raises RuntimeError('write() failed: ...')
            raise self._failed(err) from err
        return False

    def _close_writer(self):
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    def _failed(self, err: Exception) -> ShardWriteError:
        text = str(err).splitlines()[0] if str(err) else type(err).__name__
        reason = disk_full_reason(err) or text[:300]
        name = next((n for n in self.names if n in text), getattr(err, "filename", None))
        room = (f"; the {self.num_records} records take about "
                f"{self._bytes / self.count * self.num_records / 2**20:.0f} MiB" if self.count else "")
        return ShardWriteError(
            f"the shards could not be written in {self.out}: {reason}"
            + (f" ({os.path.basename(str(name))})" if name else "")
            + f" after {self.count} records{room}. The folder has no meta.json, so nothing reads "
            f"them: free space there and run the same command again (it goes on after the last "
            f"complete shard), or pick another --out")

    def close(self, meta: dict, hand_faces, obj_faces, hand=None) -> None:
        """Finish the last shard, write faces.npz and meta.json (written last: marks completion).
        ``hand``: the source's hand model (template_verts, joint_regressor, tip_vertex_ids), kept in
        faces.npz so the network is built from the shards alone (no MANO file, the dataset's
        fingertip vertices)."""
        try:
            self._close_writer()
        except (RuntimeError, OSError) as err:
            raise self._failed(err) from err
        used = -(-self.count // self.per_shard) if self.count else 0
        for name in self.names[used:]:  # fewer records than planned (skipped frames)
            (self.out / name).unlink(missing_ok=True)
        arrays = {"hand_faces": np.asarray(hand_faces, np.int32),
                  "obj_faces": np.asarray(obj_faces, np.int32)}
        if hand is not None:
            arrays.update(hand_template=np.asarray(hand.template_verts, np.float32),
                          hand_joint_regressor=np.asarray(hand.joint_regressor, np.float32),
                          hand_tip_ids=np.asarray(hand.tip_vertex_ids, np.int32))
        meta = dict(meta, format=FORMAT, num_records=self.count, shards=self.names[:used])
        try:
            with atomic_write(self.out / "faces.npz", "wb") as f:
                np.savez(f, **arrays)
            write_text_atomic(self.out / "meta.json", json.dumps(meta, indent=2))  # last: complete
        except OSError as err:
            raise self._failed(err) from err

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            self._close_writer()
        except (RuntimeError, OSError) as err:
            if exc_type is None:  # else the error in flight (often this one's cause) is the one told
                raise self._failed(err) from err


def read_meta(path):
    """-> (meta dict, faces {'hand_faces', 'obj_faces'[, 'hand_template', 'hand_joint_regressor',
    'hand_tip_ids']}, [shard paths]); clear errors if incomplete."""
    path = pathlib.Path(path)
    meta_file = path / "meta.json"
    if not meta_file.exists():
        raise FileNotFoundError(f"{meta_file}: not found (write shards with python -m sgf_jax.data.prepare; "
                                f"meta.json is written last, so its absence also means an unfinished run)")
    meta = json.loads(meta_file.read_text())
    if meta.get("format") != FORMAT:
        raise DataFileError(f"{meta_file}: format {meta.get('format')!r}, expected {FORMAT!r}")
    with np.load(path / "faces.npz", allow_pickle=False) as f:
        faces = {k: f[k] for k in f.files}
    files = [path / name for name in meta["shards"]]
    missing = [str(f) for f in files if not f.exists()]
    if missing:
        raise FileNotFoundError(f"{path}: shard files listed in meta.json are missing: {missing[:3]}")
    if not files:
        raise DataFileError(f"{path}: meta.json lists no shards (0 records)")
    return meta, faces, files
