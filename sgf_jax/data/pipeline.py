"""The grain pipeline: source -> (shuffle, shard by JAX process) -> transform in workers -> batches.

    loader = make_loader(DataConfig(source="synth", split="train", batch_size=32, num_workers=2),
                         TransformConfig(pose_grid=32, augment=True))
    it = iter(loader)            # a BatchIterator; next(it) -> dict of (B_host, ...) numpy arrays
    state = it.get_state()       # bytes; it.set_state(state) on a fresh iterator resumes exactly

grain's DataLoader (IndexSampler + a RandomMapTransform + Batch) reads, transforms and batches
examples in `num_workers` processes (0 = in the calling process); batches cross from a worker in
one shared-memory transfer. Each record's rng is derived by grain from (seed, epoch, record
index), so an example does not depend on the worker count or on which host reads it (which batch
holds it does: each worker batches its own records). Frames the transform skipped (too few points
in the crop, `on_empty='skip'`) travel as blank rows marked `_skipped`; the consumer drops and
*counts* them (`it.stats`) and refills, so batches always have `batch_size // process_count`
examples, and the saved state (the grain state before the worker batch being read, plus how many
of its rows were used, plus the counters) makes a restored iterator yield the same next batch.
"""
from __future__ import annotations

import dataclasses
import gc
import json
import logging
import re
from typing import Any, Mapping

import grain.python as grain
import numpy as np

from sgf_jax.data import sources as sources_lib
from sgf_jax.data.transforms import STAT_KEYS, MeshSampler, Transform, TransformConfig, make_example

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Loader settings.

    source / split / source_kwargs: `sources.make_source(source, split, **source_kwargs)`.
    batch_size: the GLOBAL batch; each of the jax.process_count() hosts yields batch_size / count.
    shuffle, seed: a fresh permutation per epoch from the seed; the seed also drives augmentation.
    num_epochs: None = repeat forever (training); 1 for one pass (evaluation, prepare).
    num_workers: grain worker processes (0 = in-process); worker_buffer_size: per worker.
    read_threads / read_buffer: grain's threads (and their element buffer) per process that read
      and transform records. 0 = synchronous, in the worker (or the caller when num_workers = 0):
      best for this CPU-bound numpy chain, where threads only contend for the GIL (measured: 1.4x
      less CPU per example than 1 thread, in-process); threads help I/O-bound sources.
    drop_remainder: drop a last partial batch (training); False keeps it (evaluation).
    shard_by_process: each JAX process reads its own slice of the records (multi-host).
    """
    source: str = "synth"
    split: str = "train"
    source_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    batch_size: int = 8
    shuffle: bool = True
    seed: int = 0
    num_epochs: int | None = None
    num_workers: int = 0
    worker_buffer_size: int = 4
    read_threads: int = 0
    read_buffer: int = 64
    drop_remainder: bool = True
    shard_by_process: bool = True

    def __post_init__(self):
        if self.batch_size <= 0:
            raise ValueError(f"DataConfig.batch_size: expected > 0, got {self.batch_size}")
        if self.num_workers < 0:
            raise ValueError(f"DataConfig.num_workers: expected >= 0, got {self.num_workers}")
        if self.read_threads < 0 or self.read_buffer < 0:
            raise ValueError(f"DataConfig.read_threads / read_buffer: expected >= 0, got "
                             f"{self.read_threads} / {self.read_buffer}")
        if self.num_epochs is not None and self.num_epochs <= 0:
            raise ValueError(f"DataConfig.num_epochs: expected None or > 0, got {self.num_epochs}")


def stream_seed(seed: int, stream: int) -> int:
    """DataConfig.seed of a training run's data stream number ``stream``. Stream 0 is the run's
    own: its seed. A stream started afresh at step s (a resume whose saved data position cannot be
    taken up, train.on_data_mismatch=restart) is number s: another order and other augmentations,
    drawn from (seed, s), so the restarted run does not see its first examples again."""
    if stream == 0:
        return seed
    return int(np.random.SeedSequence([seed % 2**32, stream]).generate_state(1)[0])


def process_shard() -> tuple[int, int]:
    """(process_index, process_count) of this JAX process (jax imported lazily)."""
    import jax
    return jax.process_index(), jax.process_count()


REASON_BYTES = 256  # a skipped frame's reason travels as this many utf-8 bytes
_NO_REASON = np.zeros(REASON_BYTES, np.uint8)


def _reason_bytes(reason: str) -> np.ndarray:
    b = np.frombuffer(reason.encode("utf-8", "replace")[:REASON_BYTES], np.uint8)
    return np.concatenate([b, _NO_REASON[len(b):]])


def _reason_str(b: np.ndarray) -> str:
    return bytes(np.asarray(b, np.uint8)).rstrip(b"\0").decode("utf-8", "replace")


def blank_example(tcfg: TransformConfig, num_hand_verts: int, num_obj_verts: int) -> dict:
    """An all-empty example with the structure of real ones (what a skipped frame is batched as)."""
    z = lambda n: np.zeros((n, 3), np.float32)
    crop = {"points_q": np.zeros((0, 3), np.int16), "hand_verts": z(num_hand_verts),
            "obj_verts": z(num_obj_verts), "joints": z(21), "corners": z(8),
            "center": np.zeros(3, np.float32), "cube": np.float32(tcfg.cube_mm), "obj_id": np.int32(-1),
            "frame_id": np.int64(-1), "has_hand": np.bool_(False), "_nan_pixels": np.int32(0),
            "_few_points": np.int32(0)}
    sampler = MeshSampler(np.zeros((0, 3), np.int64))
    return make_example(crop, dataclasses.replace(tcfg, augment=False), sampler, sampler)


_WATCHING: list[int] = []  # this process's id, once its parent watch runs


def end_with_parent() -> None:
    """In a worker process (multiprocessing's spawn, as grain starts them): a daemon thread that
    ends this process when its parent has gone. grain's workers otherwise outlive a parent that
    was killed (SIGKILL, the OOM killer, a crash), waiting on their queues with a few hundred MB
    each. Also sets the worker's log format to the main process's. A no-op in a process that no
    multiprocessing parent started, and once per process."""
    import multiprocessing
    import os
    import threading

    parent = multiprocessing.parent_process()
    if parent is None or _WATCHING == [os.getpid()]:
        return
    _WATCHING[:] = [os.getpid()]

    def watch():
        parent.join()  # its sentinel: readable once the parent process has ended
        os.write(2, f"sgf_jax data worker {os.getpid()}: its parent (pid {parent.pid}) is gone; "
                    f"exiting\n".encode())
        os._exit(1)

    threading.Thread(target=watch, name="sgf_jax-parent-watch", daemon=True).start()
    # the worker's warnings (a dataset's bad frames) in the main process's format, not logging's
    # default 'WARNING:sgf_jax.data.bad_frames:...'; the same level as before (warnings up)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(message)s", datefmt="%H:%M:%S",
                        force=True)


class EndsWithParent:
    """Mixed into the project's grain operations: unpickled in a worker process, the operation
    starts end_with_parent there."""

    def __setstate__(self, state):
        self.__dict__.update(state)
        end_with_parent()


class TransformOp(EndsWithParent, grain.RandomMapTransform):
    """The transform chain as a grain random map (module level, so worker processes can unpickle it).

    Every output has one structure, so that grain can batch examples inside the worker processes
    (one shared-memory transfer per batch instead of one pickled dict per example: with 2 workers
    the 2-core machine went from ~500 to ~1,230 examples/s at 88/44, benchmarks/data.py (d)): a skipped frame becomes `blank` with `_skipped` = 1 (2: its source has warned about it) and its reason
    (utf-8 bytes); the consumer (BatchIterator) drops and counts those rows.
    """

    def __init__(self, transform: Transform, blank: dict):
        self.transform, self.blank = transform, blank

    def random_map(self, element, rng: np.random.Generator):
        ex = self.transform(element, rng)
        if "_skipped" in ex:
            out = dict(self.blank, frame_id=np.int64(ex.get("frame_id", -1)),
                       _skipped=np.int32(ex["_skipped"]))  # 2: its source has logged it
            out["_reason"] = _reason_bytes(str(ex.get("_reason", "skipped")))
            return out
        for key in ("hand_verts", "obj_verts"):
            if ex[key].shape != self.blank[key].shape:
                raise ValueError(f"frame {ex.get('frame_id')}: {key} has shape {ex[key].shape}, but the "
                                 f"source's faces give {self.blank[key].shape} (vertices = max face index + 1)")
        ex["_skipped"], ex["_reason"] = np.int32(0), _NO_REASON
        return ex


class _StableRepr:
    """A source with a deterministic repr, for sources that lack one (grain compares the source's
    repr when a saved state is restored; object.__repr__ holds a memory address)."""

    def __init__(self, source, name: str):
        self.source, self.name = source, name

    def __len__(self):
        return len(self.source)

    def __getitem__(self, index):
        return self.source[index]

    def __repr__(self):
        return self.name


def stable_repr(source, split: str, source_kwargs) -> str:
    """A source's own repr, or, for one without (object's holds a memory address: never the same
    twice), its class, split, length and constructor arguments."""
    if type(source).__repr__ is not object.__repr__:
        return repr(source)
    kwargs = ", ".join(f"{k}={v!r}" for k, v in sorted(dict(source_kwargs).items()))
    return f"{type(source).__name__}(split={split!r}, len={len(source)}, {kwargs})"


def _with_stable_repr(source, cfg: DataConfig):
    if type(source).__repr__ is not object.__repr__:
        return source
    return _StableRepr(source, stable_repr(source, cfg.split, cfg.source_kwargs))


class Loader:
    """An iterable over batches; `iter(loader)` starts a fresh `BatchIterator` at the beginning."""

    def __init__(self, cfg: DataConfig, tcfg: TransformConfig, source=None,
                 shard: tuple[int, int] | None = None):
        self.cfg, self.tcfg = cfg, tcfg
        self.source = source if source is not None else sources_lib.make_source(
            cfg.source, cfg.split, **dict(cfg.source_kwargs))
        if getattr(self.source, "kind", None) == "crop" and hasattr(self.source, "cube_mm") \
                and abs(self.source.cube_mm - tcfg.cube_mm) > 1e-6:
            raise ValueError(f"shards were cropped with cube_mm={self.source.cube_mm}, but "
                             f"TransformConfig.cube_mm={tcfg.cube_mm}; re-run prepare or match the config")
        index, count = shard if shard is not None else (process_shard() if cfg.shard_by_process else (0, 1))
        if cfg.batch_size % count:
            raise ValueError(f"DataConfig.batch_size={cfg.batch_size} is not divisible by the "
                             f"{count} JAX processes")
        self.host_batch = cfg.batch_size // count
        self.shard_options = grain.ShardOptions(shard_index=index, shard_count=count, drop_remainder=True)
        if len(self.source) < count:
            raise ValueError(f"source {cfg.source!r} has {len(self.source)} records, fewer than {count} hosts")
        self.transform = Transform(tcfg, self.source.hand_faces, self.source.obj_faces,
                                   kind=getattr(self.source, "kind", "frame"))
        sampler = grain.IndexSampler(num_records=len(self.source), shard_options=self.shard_options,
                                     shuffle=cfg.shuffle, num_epochs=cfg.num_epochs, seed=cfg.seed)
        self.blank = blank_example(tcfg, int(np.max(self.source.hand_faces)) + 1,
                                   int(np.max(self.source.obj_faces)) + 1)
        # Batches of host_batch are formed in the workers (skipped frames included, as blank rows);
        # the consumer drops the skipped rows and refills to exactly host_batch examples.
        self._grain = grain.DataLoader(data_source=_with_stable_repr(self.source, cfg), sampler=sampler,
                                       operations=[TransformOp(self.transform, self.blank),
                                                   grain.Batch(self.host_batch, drop_remainder=False)],
                                       worker_count=cfg.num_workers,
                                       worker_buffer_size=cfg.worker_buffer_size,
                                       read_options=grain.ReadOptions(
                                           num_threads=cfg.read_threads,
                                           prefetch_buffer_size=cfg.read_buffer if cfg.read_threads else 0),
                                       shard_options=self.shard_options)

    def __iter__(self) -> "BatchIterator":
        return BatchIterator(self)


_REPR_FIELD = re.compile(r"(\w+)=([^,()]+)")  # 'name=value' in a repr such as grain's IndexSampler's
# the folders and files a source reads (ShardSource's path; a dataset's root, MANO file or folder,
# YCB models folder and sphere cache): where the data is, not what it is; in a repr (root='/data'),
# a dict's repr ('root': '/data') and a config override (data.root=/data)
_LOCATION_NAMES = "path|root|mano_path|mano_dir|models_dir|cache_dir"
_LOCATION_FIELD = re.compile(rf"\b({_LOCATION_NAMES})="
                             r"('(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\")")
_LOCATION_ITEM = re.compile(rf"(['\"](?:{_LOCATION_NAMES})['\"]): "
                            r"('(?:[^'\\]|\\.)*'|\"(?:[^\"\\]|\\.)*\")")
_LOCATION_OVERRIDE = re.compile(rf"^((?:--)?(?:\w+\.)*(?:{_LOCATION_NAMES}))=.*$", re.S)


def source_identity(source_repr: str) -> str:
    """A source's repr without the locations it reads (`_LOCATION_FIELD`): the same for the same
    data copied elsewhere (a job's node-local scratch, a renamed folder), so a checkpoint's data
    position is taken up there; the split, its length and the settings still have to match."""
    return _LOCATION_FIELD.sub(r"\1=...", source_repr)


def without_locations(value):
    """``value`` (str, or lists / dicts of them) with the locations a source reads replaced by
    '...': in reprs (`source_identity`), dict reprs ('root': '/data') and config overrides
    (data.root=/data). What a description of a source says it is, not where it lies."""
    if isinstance(value, str):
        return _LOCATION_OVERRIDE.sub(r"\1=...", _LOCATION_ITEM.sub(r"\1: ...", source_identity(value)))
    if isinstance(value, (list, tuple)):
        return [without_locations(v) for v in value]
    if isinstance(value, dict):
        return {k: without_locations(v) for k, v in value.items()}
    return value


# BatchIterator.stats: examples delivered, frames skipped, frames with NaN depth and their NaN
# pixels, frames kept (on_empty='keep') with fewer than min_points points in the crop
NEW_STATS = {"examples": 0, "skipped": 0, "nan_frames": 0, "nan_pixels": 0, "few_point_frames": 0}


class BatchIterator:
    """Batches of examples with exact save / restore; skipped frames counted in `stats`.

    The workers deliver chunks of host_batch rows (skipped frames as blank rows); a batch takes the
    next host_batch non-skipped rows, across chunks. The state is the grain state before the chunk
    being read plus the number of its rows already used: on restore that chunk is read again (its
    examples depend only on (seed, index)) and those rows are passed over.
    get_state() -> bytes and set_state(bytes) (the interface grain's PyGrainCheckpointHandler uses
    for non-dataset iterators, so orbax can store it: see docs/data.md).
    """

    def __init__(self, loader: Loader):
        self.loader = loader
        self._it = iter(loader._grain)
        self._chunk, self._row, self._chunk_state = None, 0, None
        self.stats = dict(NEW_STATS)
        self.last_skip_reasons: list[str] = []

    def __iter__(self):
        return self

    def _read_chunk(self) -> None:
        state = self._it.get_state()
        chunk = next(self._it)  # StopIteration at the end of the last epoch
        # Plain ndarray copies: a worker's batch arrives in shared memory as grain's
        # SharedMemoryArray (indexing through a Python-level __getitem__), unlinked when collected.
        # Copying (bit-packed grids, ~0.15 MB per example at 88/44) releases each segment as soon
        # as its chunk is read, so none is still held, or reported as leaked, at close / exit.
        self._chunk = {k: v if type(v) is np.ndarray else np.array(v, copy=True)
                       for k, v in chunk.items()}
        del chunk
        self._row, self._chunk_state = 0, state

    def __next__(self) -> dict:
        if self._it is None:
            raise RuntimeError("BatchIterator: used after close()")
        parts, need = [], self.loader.host_batch
        while need:
            if self._chunk is None or self._row >= len(self._chunk["_skipped"]):
                try:
                    self._read_chunk()
                except StopIteration:
                    self._chunk = None
                    if parts and not self.loader.cfg.drop_remainder:
                        break
                    raise
            chunk, start = self._chunk, self._row
            rows = np.arange(start, len(chunk["_skipped"]))
            valid = rows[chunk["_skipped"][start:] == 0]
            end = valid[need - 1] + 1 if len(valid) >= need else rows[-1] + 1 if len(rows) else start
            use = valid[:need]
            for r in rows[:end - start]:
                if chunk["_skipped"][r]:
                    self._count_skip(_reason_str(chunk["_reason"][r]), announced=chunk["_skipped"][r] == 2)
            nan = chunk["_nan_pixels"][use]
            self.stats["nan_frames"] += int((nan > 0).sum())
            self.stats["nan_pixels"] += int(nan.sum())
            self.stats["few_point_frames"] += int(chunk["_few_points"][use].sum())
            parts.append({k: v[use] for k, v in chunk.items() if k not in STAT_KEYS})
            need -= len(use)
            self._row = end
        batch = parts[0] if len(parts) == 1 else {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        self.stats["examples"] += len(batch["frame_id"])
        return batch

    def _count_skip(self, reason: str, announced: bool = False):
        """Count a dropped frame; warn for the first 10 and every 100th, except the first 10 that
        their source has warned about already (a dataset's bad frames: bad_frames.BadFrames)."""
        self.stats["skipped"] += 1
        self.last_skip_reasons = (self.last_skip_reasons + [reason])[-10:]
        n = self.stats["skipped"]
        if (n <= 10 and not announced) or n % 100 == 0:
            log.warning("skipped frame (%d so far): %s", n, reason)

    def get_state(self) -> bytes:
        """The position after the last batch returned, plus the counters (JSON bytes)."""
        if self._chunk is not None and self._row < len(self._chunk["_skipped"]):
            grain_state, row = self._chunk_state, self._row
        else:
            grain_state, row = self._it.get_state(), 0
        out = {"grain": grain_state.decode(), "row": int(row), "stats": self.stats}
        fingerprint = getattr(self.loader.source, "fingerprint", None)  # shards' and datasets' frames
        if fingerprint is not None:
            out["source_fingerprint"] = fingerprint
        return json.dumps(out).encode()

    def state_mismatch(self, saved: bytes | str) -> list[str]:
        """What differs between a saved state (get_state's bytes, e.g. a checkpoint's) and this
        iterator such that set_state cannot resume it (grain would refuse it): the worker count,
        the sampler (the split's size, shuffling, seed, this process's shard) or the source (but
        for its location: `source_identity`). [] when it can resume it, or when `saved` is not
        such a state (set_state reports that)."""
        try:
            state = json.loads(saved)
            old = json.loads(state["grain"])
        except (ValueError, KeyError, TypeError):
            return []
        if not isinstance(old, dict):
            return []
        new = json.loads(self._it.get_state())
        out = []
        if old.get("worker_count") != new.get("worker_count"):
            out.append(f"worker processes: saved {old.get('worker_count')}, this run {new.get('worker_count')}")
        if old.get("sampler") != new.get("sampler"):
            a, b = (dict(_REPR_FIELD.findall(str(x.get("sampler")))) for x in (old, new))
            fields = [f"{k} {a.get(k)} -> {b.get(k)}" for k in dict.fromkeys([*a, *b]) if a.get(k) != b.get(k)]
            out.append("sampler: " + (", ".join(fields) or f"{old.get('sampler')} -> {new.get('sampler')}"))
        other = self._other_source(state, old, new)
        return out + ([other] if other else [])

    def _other_source(self, state: dict, old: dict, new: dict) -> str | None:
        """Why the source of a saved state (``state``, its grain state ``old``) is not this one's
        (grain state ``new``): another repr but for the locations (`source_identity`), or other
        records than the saved fingerprint's (where both have one: ShardSource's, of its records;
        the HO-3D and DexYCB sources', of their frame lists: `sources.frames_fingerprint`)."""
        if source_identity(str(old.get("data_source"))) != source_identity(str(new.get("data_source"))):
            return f"source: saved {old.get('data_source')}, this run {new.get('data_source')}"
        theirs = state.get("source_fingerprint")
        ours = getattr(self.loader.source, "fingerprint", None)
        if theirs is not None and ours is not None and theirs != ours:
            return (f"source: {new.get('data_source')} holds other records than the saved "
                    f"{old.get('data_source')} (fingerprint {theirs} -> {ours})")
        return None

    def set_state(self, state: bytes) -> None:
        """Take up a saved position (get_state's bytes); a state saved with the same source at
        another location (`source_identity`) is taken up here, saying so; ValueError naming what
        `state_mismatch` finds."""
        problems = self.state_mismatch(state)
        if problems:
            raise ValueError(f"this data position cannot be taken up here: {'; '.join(problems)}")
        s = json.loads(state.decode() if isinstance(state, (bytes, bytearray)) else state)
        grain_state = s["grain"]
        saved, here = json.loads(grain_state), json.loads(self._it.get_state())
        if isinstance(saved, dict) and saved.get("data_source") != here.get("data_source"):
            log.info("the data source moved (saved %s, this run %s): taking up its position here",
                     saved.get("data_source"), here.get("data_source"))  # the same records
            grain_state = json.dumps({**saved, "data_source": here.get("data_source")})
        self._it.set_state(grain_state.encode())
        self._chunk = None
        if s.get("row", 0):
            self._read_chunk()
            self._row = int(s["row"])
        self.stats = {**NEW_STATS, **s["stats"]}  # states saved before a counter existed

    def close(self) -> None:
        """Stop the worker processes and free their shared-memory buffers (also on `with` exit)."""
        close_grain_iterator(self._it)
        self._it = None  # collected now, not during interpreter shutdown (grain's __del__ is noisy then)
        if self.loader.cfg.num_workers:  # in-process reads put nothing in shared memory
            release_shared_memory()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def start_prefetch(self) -> None:
        """Start the grain workers early (called by grain's checkpoint handler after restore)."""
        if hasattr(self._it, "start_prefetch"):
            self._it.start_prefetch()


def close_grain_iterator(it) -> None:
    """Stop a grain DataLoaderIterator's workers and threads and release its shared memory (then
    drop the iterator and call `release_shared_memory`)."""
    inner = getattr(it, "_iterator", None)
    if inner is not None and hasattr(inner, "close"):
        inner.close()


def release_shared_memory() -> None:
    """Free the worker outputs a closed grain iterator still holds in shared memory, now: grain's
    iterators keep the last ones in reference cycles (freed by the cyclic GC, maybe only at exit,
    after multiprocessing's resource tracker has reported them as leaked: "There appear to be 38
    leaked shared_memory objects" after a one-pass read with 2 workers), and its main process
    unlinks segments in a background thread (`SharedMemoryArray.enable_async_del`), whose
    pending requests are waited for here."""
    gc.collect()
    try:  # grain's private deletion pool (one thread, in order): a no-op behind the pending ones
        from grain._src.python.ipc.shared_memory_array import SharedMemoryArray
        pool = getattr(SharedMemoryArray, "_del_thread_pool", None)
    except ImportError:
        pool = None
    if pool is not None:
        pool.apply(int)


def make_loader(cfg: DataConfig, tcfg: TransformConfig, source=None, shard=None) -> Loader:
    """The Loader for `cfg` (`source` overrides cfg.source; `shard` = (index, count) overrides JAX's)."""
    return Loader(cfg, tcfg, source=source, shard=shard)


def make_iterator(cfg: DataConfig, tcfg: TransformConfig, source=None, shard=None) -> BatchIterator:
    """iter(make_loader(...))."""
    return iter(make_loader(cfg, tcfg, source=source, shard=shard))


def skipped_summary(it: BatchIterator) -> str:
    """One line for logs: examples delivered, frames skipped (and why, last reason), NaN depth seen."""
    s = it.stats
    last = f"; last: {it.last_skip_reasons[-1]}" if it.last_skip_reasons else ""
    return (f"{s['examples']} examples, {s['skipped']} frames skipped{last}; "
            f"{s['nan_frames']} frames with NaN depth ({s['nan_pixels']} pixels treated as missing)"
            + (f"; {s['few_point_frames']} frames kept with fewer than min_points points in the crop"
               if s["few_point_frames"] else ""))
