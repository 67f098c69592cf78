"""grain RandomAccessDataSources: `len(source)`, `source[i] -> record`, plus mesh metadata.

Every source exposes
- `kind`: 'frame' (records are frames, docs/interfaces.md "frames") or 'crop' (crop records from
  `transforms.crop_frame`, as stored in shards);
- `hand_faces (F, 3)`, `obj_faces (5120, 3)`, `hand_model_name`;
- optionally `object_names`: {obj_id: name} for the records' `obj_id` (per-object reports).
Records are deterministic functions of the index (no hidden state), so any worker may read any index.

Registry: `SOURCES` maps a name to a constructor `(split, **kwargs) -> source`. Real-dataset modules
register themselves with `register_source` when imported; `make_source` imports the module named in
`PLUGINS` the first time its name is asked for.
"""
from __future__ import annotations

import hashlib
import importlib
import inspect
import json
import logging
import pathlib
from typing import Callable, NamedTuple

import numpy as np

from sgf_jax.geometry import icosphere
from sgf_jax.data import shards

log = logging.getLogger(__name__)


def _object_names(source_name: str) -> dict[int, str] | None:
    """{obj_id: name} of the records of a source registered as ``source_name`` (shard meta)."""
    if source_name.startswith("synth"):
        from sgf_jax.objects.library import OBJECT_NAMES
        return dict(enumerate(OBJECT_NAMES))
    if source_name.startswith(("ho3d", "dexycb")):
        from sgf_jax.data.ycb import YCB_CLASSES
        return dict(YCB_CLASSES)
    return None


class SpheresSource:
    """Analytic frames: a 'hand' sphere and an 'object' sphere rendered exactly (ray-sphere).

    A tiny, dependency-free source for tests and benchmarks of the transform chain. Deterministic
    from (seed, index); `split` picks the seed range ('train' 0.., 'val' 10^6.., 'test' 2*10^6..).
    The hand mesh is an icosphere (level `hand_level`), joints are 21 points on its visible cap,
    the object is the level-4 icosphere, corners its bounding box.
    """
    kind = "frame"
    hand_model_name = "sphere"

    def __init__(self, split: str = "train", num_frames: int = 1000, seed: int = 0,
                 width: int = 160, height: int = 120, hand_level: int = 2):
        offsets = {"train": 0, "val": 1_000_000, "test": 2_000_000}
        if split not in offsets:
            raise ValueError(f"SpheresSource.split: expected one of {list(offsets)}, got {split!r}")
        self.split, self.num_frames, self.seed = split, int(num_frames), int(seed)
        self.offset = offsets[split]
        self.width, self.height = int(width), int(height)
        f = 617.0 * width / 640.0
        self.K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float32)
        self.hand_unit, self.hand_faces = icosphere(hand_level)
        self.obj_unit, self.obj_faces = icosphere(4)

    def __len__(self) -> int:
        return self.num_frames

    def __repr__(self) -> str:  # grain checks the source of a restored state by repr
        return (f"SpheresSource(split={self.split!r}, num_frames={self.num_frames}, seed={self.seed}, "
                f"width={self.width}, height={self.height}, hand_faces={len(self.hand_faces)})")

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < self.num_frames:
            raise IndexError(f"SpheresSource: index {index} out of range [0, {self.num_frames})")
        rng = np.random.default_rng([self.seed, self.offset + int(index)])
        hand_c = np.array([rng.uniform(-60, 60), rng.uniform(-40, 40), rng.uniform(350, 700)])
        hand_r = rng.uniform(30, 45)
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        obj_r = rng.uniform(25, 45)
        obj_c = hand_c + direction * (hand_r + obj_r) * rng.uniform(0.9, 1.1)
        depth = _render_spheres(self.K, self.height, self.width, [(hand_c, hand_r), (obj_c, obj_r)])
        cap = rng.normal(size=(21, 3)) * [0.4, 0.4, 0.1] + [0, 0, -1]  # toward the camera
        cap /= np.linalg.norm(cap, axis=1, keepdims=True)
        lo, hi = obj_c - obj_r, obj_c + obj_r
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        return {
            "depth": depth, "K": self.K.copy(),
            "joints": (hand_c + hand_r * cap).astype(np.float32),
            "hand_verts": (hand_c + hand_r * self.hand_unit).astype(np.float32),
            "obj_verts": (obj_c + obj_r * self.obj_unit).astype(np.float32),
            "obj_corners": corners.astype(np.float32),
            "obj_id": np.int32(index % 10), "frame_id": np.int64(self.offset + index),
        }


def _render_spheres(K, height, width, spheres) -> np.ndarray:
    """Exact z-buffer depth (H, W) float32 mm of spheres [(center (3,), radius)], 0 = background."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
    dd = (d * d).sum(-1)
    depth = np.full((height, width), np.inf)
    for c, r in spheres:
        dc = d @ np.asarray(c, np.float64)
        disc = dc * dc - dd * (np.dot(c, c) - r * r)
        t = (dc - np.sqrt(np.maximum(disc, 0.0))) / dd  # nearest root: z of the hit (d_z = 1)
        depth = np.where((disc > 0) & (t > 0) & (t < depth), t, depth)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


class SynthSource:
    """Frames from the synthetic scene generator `sgf_jax.data.synth.SynthFrames(cfg, split)`.

    `synth_config`: a `SynthConfig`, or None for its defaults; keyword overrides (e.g. width=160,
    num_train=100) are applied on top with dataclasses.replace. Deterministic from (seed, index),
    so this source needs no files.
    """
    kind = "frame"

    def __init__(self, split: str = "train", synth_config=None, **overrides):
        import dataclasses
        from sgf_jax.data.synth import SynthConfig, SynthFrames  # the synthetic-scenes module
        cfg = synth_config if synth_config is not None else SynthConfig()
        if overrides:
            unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(cfg)})
            if unknown:
                raise ValueError(f"SynthSource: unknown SynthConfig fields {unknown}")
            cfg = dataclasses.replace(cfg, **overrides)
        self.synth_config, self.split = cfg, split
        self.frames = SynthFrames(cfg, split)
        self.hand_faces = np.asarray(self.frames.hand_faces)
        self.obj_faces = np.asarray(self.frames.obj_faces)
        self.hand_model_name = getattr(self.frames, "hand_model_name", cfg.hand_model)
        self.object_names = _object_names("synth")

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:  # grain checks the source of a restored state by repr
        return f"SynthSource(split={self.split!r}, {self.synth_config!r})"

    def __getitem__(self, index: int) -> dict:
        return self.frames[index]


class StoredHand(NamedTuple):
    """The arrays of the hand model shards were made from, as prepare stored them: what the
    network is built from (sgf_jax.training.task.model_assets), without the model's files."""
    template_verts: np.ndarray  # (V, 3) float32 mm, the rest pose at shape 0
    joint_regressor: np.ndarray  # (16, V) float32
    tip_vertex_ids: np.ndarray  # (5,) int32, thumb..little


def source_hand(source):
    """The hand model of a source's frames (template_verts, joint_regressor, tip_vertex_ids), or
    None (the spheres stand-in; shards written before prepare stored it)."""
    return (getattr(source, "hand", None) or getattr(source, "mano", None)
            or getattr(getattr(source, "frames", None), "hand", None))


class ShardSource:
    """Crop records read back from ArrayRecord shards written by `python -m sgf_jax.data.prepare`.

    `path`: the shard directory (holding meta.json, faces.npz and *.array_record files).
    `meta` gives the crop settings the shards were made with (cube_mm, center, source, split);
    `hand` the source's hand model arrays (a StoredHand) where prepare stored them.
    """
    kind = "crop"

    def __init__(self, split: str | None = None, path: str | None = None):
        if path is None:
            raise ValueError("ShardSource: 'path' (the directory written by sgf_jax.data.prepare) is required")
        self.path = pathlib.Path(path)
        self.meta, faces, files = shards.read_meta(self.path)
        if split is not None and split != self.meta.get("split"):
            raise ValueError(f"ShardSource: {self.path} holds split {self.meta.get('split')!r}, "
                             f"asked for {split!r}")
        self.hand_faces, self.obj_faces = faces["hand_faces"], faces["obj_faces"]
        self.hand = (StoredHand(faces["hand_template"], faces["hand_joint_regressor"],
                                faces["hand_tip_ids"]) if "hand_template" in faces else None)
        self.hand_model_name = self.meta.get("hand_model_name", "unknown")
        if self.hand is None and self.hand_model_name.startswith("mano"):
            log.warning("%s: written before prepare stored the hand model's arrays; the network "
                        "is built from MANO's file with its default fingertip vertices, which may "
                        "not be this dataset's (run prepare again to keep them)", self.path)
        self.cube_mm = float(self.meta["cube_mm"])
        self.object_names = _object_names(str(self.meta.get("source", "")))
        import grain.python as grain
        self._records = grain.ArrayRecordDataSource([str(f) for f in files])
        if len(self._records) != self.meta["num_records"]:
            raise ValueError(f"ShardSource: {self.path}: shards hold {len(self._records)} records, "
                             f"meta.json says {self.meta['num_records']}")
        # what the records are, wherever they lie: their count and the first, middle and last
        # records' bytes (a saved data position is taken up only on the same records)
        n = len(self._records)
        digest = hashlib.sha1(str(n).encode())
        for i in sorted({0, n // 2, n - 1}) if n else ():
            digest.update(self._records[i])
        self.fingerprint = digest.hexdigest()[:16]

    def __len__(self) -> int:
        return len(self._records)

    def __repr__(self) -> str:  # grain checks the source of a restored state by repr
        return f"ShardSource(path={str(self.path)!r}, num_records={len(self._records)})"

    def __getitem__(self, index: int) -> dict:
        return shards.deserialize(self._records[index])


def frames_fingerprint(*parts) -> str:
    """16 hex digits naming which frames a dataset source reads (its frame list, in order), the
    same wherever the dataset lies: a saved data position is taken up only on the same frames
    (`BatchIterator.state_mismatch`; ShardSource's holds its records' bytes)."""
    digest = hashlib.sha1()
    for part in parts:
        digest.update(np.ascontiguousarray(part).tobytes() if isinstance(part, np.ndarray)
                      else repr(part).encode())
        digest.update(b"\0")
    return digest.hexdigest()[:16]


SOURCES: dict[str, Callable[..., object]] = {
    "spheres": SpheresSource,
    "synth": SynthSource,
    "shards": ShardSource,
}

# Modules that call register_source(...) for these names when imported (the datasets engineer's).
PLUGINS = {"ho3d_v2": "sgf_jax.data.ho3d", "ho3d_v3": "sgf_jax.data.ho3d",
           "dexycb_s1": "sgf_jax.data.dexycb"}


def register_source(name: str, constructor: Callable[..., object]) -> None:
    """Add a source constructor `(split, **kwargs) -> source` under `name`."""
    SOURCES[name] = constructor


def make_source(name: str, split: str, **kwargs):
    """The source `name` for `split`; kwargs go to its constructor (e.g. root=..., path=...)."""
    if name not in SOURCES and name in PLUGINS:
        importlib.import_module(PLUGINS[name])
    if name not in SOURCES:
        raise ValueError(f"data source {name!r}: unknown; known: {sorted(set(SOURCES) | set(PLUGINS))}")
    params = inspect.signature(SOURCES[name]).parameters
    if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(kwargs) - set(params))
        if unknown:  # the constructor's TypeError, as a setting's error naming the source
            raise ValueError(f"data source {name!r}: no setting {', '.join(map(repr, unknown))}; its "
                             f"settings: {', '.join(k for k in params if k != 'split')}")
    return SOURCES[name](split=split, **kwargs)


def describe(source) -> str:
    """One line naming a source and its size, for logs."""
    return json.dumps({"source": type(source).__name__, "kind": source.kind, "len": len(source)})
