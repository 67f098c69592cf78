"""HO-3D v2 / v3 as a grain RandomAccessDataSource of frames (docs/interfaces.md "frames").

On disk (shreyashampali/ho3d, SPEC 7): ROOT/{train,evaluation}/SEQ/{rgb,depth,meta}/NNNN.*,
ROOT/train.txt and ROOT/evaluation.txt listing SEQ/NNNN. Depth: 3-channel PNG (sgf_jax.io.images).
Meta: a Python-2 pickle read by the allow-list unpickler. Coordinates are OpenGL metres; frames
come out in OpenCV millimetres with joints in the canonical order.

Splits (`split=`):
- 'train' / 'val' (alias 'valid'): train.txt divided by *sequence*, deterministically: the sequences named in
  `valid_sequences`, or, if none are named, every `valid_every`-th sequence of the sorted list of
  train.txt's sequences, starting at index `valid_every - 1` (valid_every=0: no validation split).
- 'train_all': all of train.txt.
- 'evaluation' (alias 'test'): evaluation.txt in its order (the submission order). Its metas carry only the root
  joint and the object pose: joints / hand_verts repeat the wrist, has_hand is False, and center is
  (wrist + mean(obj_corners)) / 2 as the transform chain expects.

Hand meshes: MANO(handPose, handBeta, handTrans) with flat_hand_mean=True and no PCA (the mesh comes
out in the OpenGL frame and is flipped); needs the user's MANO (sgf_jax.hands.mano). Objects: the
YCB model named by objName, approximated by the deformed icosphere (sgf_jax.data.ycb), posed by
objRot / objTrans. Frames with None fields, corrupt files or a wrong-size depth are skipped and
counted (sgf_jax.data.bad_frames) or raise, by `on_bad_frame`.
"""
from __future__ import annotations

import dataclasses
import functools
import os

import numpy as np

from sgf_jax.data.bad_frames import BadFrameError, BadFrames
from sgf_jax.data.ycb import YCB_CLASSES, YcbObjects, YcbSettings, object_id
from sgf_jax.geometry.camera import gl_to_cv
from sgf_jax.geometry.rotations import axis_angle_to_matrix
from sgf_jax.hands.joints import ho3d_to_canonical
from sgf_jax.io.files import DataFileError
from sgf_jax.io.images import read_ho3d_depth
from sgf_jax.io.pickles import PickleFormatError, load_meta_pickle

TRAIN_KEYS = {"handPose": (48,), "handBeta": (10,), "handTrans": (3,), "handJoints3D": (21, 3),
              "camMat": (3, 3), "objRot": (3,), "objTrans": (3,), "objCorners3D": (8, 3),
              "objName": None}
EVAL_KEYS = {"handJoints3D": (3,), "camMat": (3, 3), "objRot": (3,), "objTrans": (3,),
             "objCorners3D": (8, 3), "objName": None}
SPLITS = ("train", "val", "train_all", "evaluation")
SPLIT_ALIASES = {"valid": "val", "test": "evaluation"}


@dataclasses.dataclass(frozen=True)
class Ho3dSettings:
    """root: the HO-3D folder (holding train/, evaluation/, train.txt); version: 2 or 3.
    valid_sequences / valid_every: the train/valid division (module docstring).
    models_dir: YCB models (None -> ROOT/../YCB_Video_Models/models); mano_dir: None -> $SGF_JAX_MANO_DIR.
    image_hw: expected depth size; on_bad_frame: 'skip' or 'raise'; log_skips: warn per skip.
    cache_dir / obj_level / obj_iters: sphere-approximation cache and settings (sgf_jax.data.ycb).
    """
    root: str
    version: int = 3
    valid_sequences: tuple[str, ...] = ()
    valid_every: int = 10
    models_dir: str | None = None
    mano_dir: str | None = None
    image_hw: tuple[int, int] = (480, 640)
    on_bad_frame: str = "skip"
    log_skips: bool = True
    cache_dir: str | None = None
    obj_level: int = 4
    obj_iters: int = 2000


def read_list(path: str) -> list[tuple[str, str]]:
    """train.txt / evaluation.txt -> [(SEQ, NNNN)]; errors name the file and line."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"HO-3D split file {path} not found (expected lines 'SEQ/NNNN')")
    out = []
    with open(path) as f:
        for i, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            parts = line.split("/")
            if len(parts) != 2 or not all(parts):
                raise DataFileError(f"{path}:{i}: expected 'SEQ/NNNN', got {line!r}")
            out.append((parts[0], parts[1]))
    if not out:
        raise DataFileError(f"{path}: lists no frames")
    return out


def split_sequences(sequences, valid_sequences=(), valid_every: int = 10) -> set[str]:
    """The validation sequences (module docstring): the named ones, else every k-th sorted."""
    seqs = sorted(set(sequences))
    if valid_sequences:
        unknown = sorted(set(valid_sequences) - set(seqs))
        if unknown:
            raise ValueError(f"HO-3D valid_sequences {unknown} are not in train.txt ({len(seqs)} sequences)")
        return set(valid_sequences)
    if valid_every <= 0:
        return set()
    return {s for i, s in enumerate(seqs) if i % valid_every == valid_every - 1}


def _field(meta: dict, key: str, shape, path: str) -> np.ndarray:
    value = meta.get(key)
    if value is None:
        raise BadFrameError(f"{path}: field {key!r} is None (a failed frame)", "none_fields")
    if shape is None:
        return value
    arr = np.asarray(value, np.float64)
    if arr.size != int(np.prod(shape)):
        raise BadFrameError(f"{path}: field {key!r} has shape {arr.shape}, expected {shape}", "bad_shape")
    return arr.reshape(shape)


class Ho3dSource:
    """HO-3D frames; `len`, `[i] -> frame`, `hand_faces`, `obj_faces`, `hand_model_name`, `skipped`,
    `hand` (the ManoModel)."""

    kind = "frame"
    hand_model_name = "mano"

    def __init__(self, split: str = "train", root: str | None = None, **kwargs):
        if not root:  # None or the configs' '' default
            raise FileNotFoundError("HO-3D: no root folder given (--config.data.root=DIR; for "
                                    "data.show, data.prepare --source: --arg root=DIR): the "
                                    "folder holding train/, evaluation/ and train.txt")
        from sgf_jax.hands.mano import mano_source_kwargs
        self.settings = s = Ho3dSettings(root=root, **mano_source_kwargs(kwargs))
        split = SPLIT_ALIASES.get(split, split)
        if split not in SPLITS:
            raise ValueError(f"HO-3D split: expected one of {SPLITS}, got {split!r}")
        if s.version not in (2, 3):
            raise ValueError(f"HO-3D version: expected 2 or 3, got {s.version}")
        if not os.path.isdir(root):
            raise FileNotFoundError(f"HO-3D root {root} not found (data.root)")
        self.split = split
        self.subdir = "evaluation" if split == "evaluation" else "train"
        items = read_list(os.path.join(root, f"{self.subdir}.txt"))
        if split in ("train", "val"):
            valid = split_sequences([q for q, _ in items], s.valid_sequences, s.valid_every)
            items = [it for it in items if (it[0] in valid) == (split == "val")]
            if not items:
                raise ValueError(f"HO-3D split {split!r} of {root}/train.txt is empty "
                                 f"(valid_sequences={s.valid_sequences}, valid_every={s.valid_every})")
        self.items = items
        from sgf_jax.data.sources import frames_fingerprint
        self.fingerprint = frames_fingerprint("ho3d", s.version, split, items)  # the frames, not their folder
        from sgf_jax.hands.mano import ManoModel
        self.mano = ManoModel(mano_dir=s.mano_dir, side="right", fingertips="ho3d", flat_hand_mean=True)
        self.hand = self.mano  # the network's hand template
        self.hand_faces = self.mano.faces
        self.object_names = dict(YCB_CLASSES)  # obj_id is the YCB class id
        models_dir = s.models_dir or os.path.join(os.path.dirname(os.path.abspath(root)),
                                                  "YCB_Video_Models", "models")
        self.objects = YcbObjects(YcbSettings(models_dir=models_dir, cache_dir=s.cache_dir,
                                              level=s.obj_level, iters=s.obj_iters))
        from sgf_jax.geometry.icosphere import icosphere
        self.obj_faces = icosphere(s.obj_level)[1]
        self.objects.prepare(self._object_names())
        self.bad = BadFrames(f"ho3d_v{s.version}/{split}", s.on_bad_frame, s.log_skips)

    @property
    def skipped(self):
        """Counter of skipped frames by reason (this process)."""
        return self.bad.counts

    def _meta_path(self, seq: str, name: str) -> str:
        return os.path.join(self.settings.root, self.subdir, seq, "meta", name + ".pkl")

    def _object_names(self) -> list[str]:
        """objName of each sequence (first readable meta); unknown names raise here."""
        names, seen = set(), set()
        for seq, name in self.items:
            if seq in seen:
                continue
            try:
                meta = load_meta_pickle(self._meta_path(seq, name))
            except PickleFormatError:
                continue
            if isinstance(meta, dict) and meta.get("objName") is not None:
                obj = str(meta["objName"])
                object_id(obj)
                names.add(obj)
                seen.add(seq)
        return sorted(names)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.items):
            raise IndexError(f"HO-3D {self.split}: index {index} out of range [0, {len(self.items)})")
        return self.bad.guard(self._read, index, index)

    def _read(self, index: int) -> dict:
        seq, name = self.items[index]
        s = self.settings
        path = self._meta_path(seq, name)
        meta = load_meta_pickle(path)
        if not isinstance(meta, dict):
            raise BadFrameError(f"{path}: meta pickle holds {type(meta).__name__}, not a dict", "bad_meta")
        keys = EVAL_KEYS if self.split == "evaluation" else TRAIN_KEYS
        f = {k: _field(meta, k, shape, path) for k, shape in keys.items()}
        depth = read_ho3d_depth(os.path.join(s.root, self.subdir, seq, "depth", name + ".png"), s.image_hw)
        obj_name = str(f["objName"])
        R = axis_angle_to_matrix(f["objRot"])  # object model frame -> OpenGL camera
        obj_gl = self.objects.approximation(obj_name).astype(np.float64) @ R.T + f["objTrans"] * 1000.0
        frame = {
            "depth": depth, "K": f["camMat"].astype(np.float32),
            "obj_verts": gl_to_cv(obj_gl).astype(np.float32),
            "obj_corners": gl_to_cv(f["objCorners3D"] * 1000.0).astype(np.float32),
            "obj_id": np.int32(object_id(obj_name)), "frame_id": np.int64(index),
        }
        if self.split == "evaluation":
            wrist = gl_to_cv(f["handJoints3D"] * 1000.0).astype(np.float32)  # (3,)
            frame.update(joints=np.tile(wrist, (21, 1)), hand_verts=np.tile(wrist, (self.mano.num_verts, 1)),
                         has_hand=np.bool_(False),
                         center=((wrist + frame["obj_corners"].mean(0)) / 2).astype(np.float32))
        else:
            verts_gl, _ = self.mano(f["handPose"], f["handBeta"], f["handTrans"] * 1000.0)
            frame.update(joints=ho3d_to_canonical(gl_to_cv(f["handJoints3D"] * 1000.0)).astype(np.float32),
                         hand_verts=gl_to_cv(verts_gl).astype(np.float32), has_hand=np.bool_(True))
        return frame

    def scan(self) -> dict:
        """Read every frame once -> {'frames', 'ok', 'skipped': {reason: n}} (under 'skip')."""
        ok = sum(1 for i in range(len(self)) if not self[i].get("_skipped"))
        return {"frames": len(self), "ok": ok, "skipped": dict(self.skipped)}


def _register() -> None:
    from sgf_jax.data.sources import register_source
    register_source("ho3d_v2", functools.partial(Ho3dSource, version=2))
    register_source("ho3d_v3", functools.partial(Ho3dSource, version=3))


_register()
