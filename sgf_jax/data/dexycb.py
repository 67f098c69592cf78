"""DexYCB (setup S1, unseen subjects) as a grain RandomAccessDataSource of frames.

On disk (NVlabs/dex-ycb-toolkit, SPEC 7): ROOT/SUBJECT/SEQUENCE/{meta.yml, SERIAL/...} with
aligned_depth_to_color_%06d.png (uint16 mm) and labels_%06d.npz (pose_y (num_obj, 3, 4),
pose_m (1, 51), joint_3d (1, 21, 3) OpenCV metres, -1 = invalid); ROOT/calibration/intrinsics/
SERIAL_640x480.yml (color fx, fy, ppx, ppy); ROOT/calibration/mano_CALIB/mano.yml (betas, the
subject's hand shape named by meta.yml's mano_calib); ROOT/models/OBJNAME/textured_simple.obj.

S1 split by subject index into SUBJECTS (the toolkit's): train [0, 1, 2, 3, 4, 5, 9], val [6],
test [7, 8]; all sequences, all 8 cameras (or `serials`); frames ordered (sequence, camera, frame)
as the toolkit, so the frame index equals the toolkit's sample index for the same serials.

Hand: pose_m = 3 global axis-angle + 45 PCA coefficients + 3 translation (m), MANO with
flat_hand_mean=False and manopth fingertips, the side's own MANO file (MANO_LEFT.pkl for left
hands); joints are the labels' joint_3d (already canonical). Left hands (`left_hands`): 'mirror'
(default) flips the image horizontally (u -> W-1-u, cx -> W-1-cx) and every 3D point (x -> -x),
so the network sees right hands only and the frame carries mirrored=True (undo with x -> -x);
'keep' leaves them as left hands (a left MANO mesh); 'skip' leaves left-hand sequences out of the
split (counted in `excluded`). Frames with joint_3d == -1 and unreadable files are skipped and
counted (sgf_jax.data.bad_frames) or raise, by `on_bad_frame`.
"""
from __future__ import annotations

import dataclasses
import os
import zipfile

import numpy as np
import yaml

from sgf_jax.data.bad_frames import BadFrameError, BadFrames
from sgf_jax.data.ycb import YCB_CLASSES, YcbObjects, YcbSettings
from sgf_jax.io.files import DataFileError

SUBJECTS = ("20200709-subject-01", "20200813-subject-02", "20200820-subject-03",
            "20200903-subject-04", "20200908-subject-05", "20200918-subject-06",
            "20200928-subject-07", "20201002-subject-08", "20201015-subject-09",
            "20201022-subject-10")
SERIALS = ("836212060125", "839512060362", "840412060917", "841412060263",
           "932122060857", "932122060861", "932122061900", "932122062010")
S1_SUBJECTS = {"train": (0, 1, 2, 3, 4, 5, 9), "val": (6,), "test": (7, 8)}
SPLIT_ALIASES = {"valid": "val", "evaluation": "test"}


@dataclasses.dataclass(frozen=True)
class DexYcbSettings:
    """root: the DexYCB folder; serials: camera indices into SERIALS (default all 8);
    left_hands: 'mirror' | 'keep' | 'skip'; models_dir: None -> ROOT/models;
    mano_dir: None -> $SGF_JAX_MANO_DIR; image_hw: expected depth size;
    on_bad_frame 'skip' | 'raise'; log_skips; cache_dir / obj_level / obj_iters (sgf_jax.data.ycb).
    """
    root: str
    serials: tuple[int, ...] = tuple(range(8))
    left_hands: str = "mirror"
    models_dir: str | None = None
    mano_dir: str | None = None
    image_hw: tuple[int, int] = (480, 640)
    on_bad_frame: str = "skip"
    log_skips: bool = True
    cache_dir: str | None = None
    obj_level: int = 4
    obj_iters: int = 2000


def _read_yaml(path: str) -> dict:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"DexYCB file {path} not found")
    try:
        with open(path) as f:
            out = yaml.safe_load(f)
    except yaml.YAMLError as e:  # its own text spans lines and repeats the path: one line here
        mark = getattr(e, "problem_mark", None)
        where = f", line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise DataFileError(f"{path}: not valid YAML ({getattr(e, 'problem', None) or e}{where})") from e
    if not isinstance(out, dict):
        raise DataFileError(f"{path}: expected a mapping, got {type(out).__name__}")
    return out


def _need(d: dict, key: str, path: str):
    if key not in d:
        raise DataFileError(f"{path}: key {key!r} missing (has {sorted(d)})")
    return d[key]


def read_intrinsics(root: str, serial: str) -> np.ndarray:
    """calibration/intrinsics/SERIAL_640x480.yml color -> K (3, 3) float32."""
    path = os.path.join(root, "calibration", "intrinsics", f"{serial}_640x480.yml")
    c = _need(_read_yaml(path), "color", path)
    fx, fy, cx, cy = (float(_need(c, k, path)) for k in ("fx", "fy", "ppx", "ppy"))
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float32)


def read_betas(root: str, calib: str) -> np.ndarray:
    """calibration/mano_CALIB/mano.yml betas -> (10,) float32."""
    path = os.path.join(root, "calibration", f"mano_{calib}", "mano.yml")
    betas = np.asarray(_need(_read_yaml(path), "betas", path), np.float32)
    if betas.shape != (10,):
        raise DataFileError(f"{path}: betas has shape {betas.shape}, expected (10,)")
    return betas


class DexYcbSource:
    """DexYCB S1 frames; `len`, `[i] -> frame`, `hand_faces`, `obj_faces`, `skipped`, `excluded`,
    `hand` (the right ManoModel), `mano` {side: ManoModel}."""

    kind = "frame"
    hand_model_name = "mano"

    def __init__(self, split: str = "train", root: str | None = None, **kwargs):
        if not root:  # None or the configs' '' default
            raise FileNotFoundError("DexYCB: no root folder given (--config.data.root=DIR; for "
                                    "data.show, data.prepare --source: --arg root=DIR): the "
                                    "folder holding the subjects and calibration/")
        from sgf_jax.hands.mano import mano_source_kwargs
        self.settings = s = DexYcbSettings(root=root, **mano_source_kwargs(kwargs))
        split = SPLIT_ALIASES.get(split, split)
        if split not in S1_SUBJECTS:
            raise ValueError(f"DexYCB S1 split: expected one of {sorted(S1_SUBJECTS)}, got {split!r}")
        if s.left_hands not in ("mirror", "keep", "skip"):
            raise ValueError(f"DexYCB left_hands: expected 'mirror', 'keep' or 'skip', got {s.left_hands!r}")
        if not os.path.isdir(root):
            raise FileNotFoundError(f"DexYCB root {root} not found (data.root)")
        bad_serials = [i for i in s.serials if not 0 <= i < len(SERIALS)]
        if bad_serials or not s.serials:
            raise ValueError(f"DexYCB serials: indices into the 8 cameras expected, got {s.serials}")
        self.split = split
        self.serials = [SERIALS[i] for i in s.serials]
        self.K = {q: read_intrinsics(root, q) for q in self.serials}
        self.sequences: list[dict] = []
        self.excluded = 0
        mapping = []
        for si in S1_SUBJECTS[split]:
            sdir = os.path.join(root, SUBJECTS[si])
            if not os.path.isdir(sdir):
                raise FileNotFoundError(f"DexYCB subject folder {sdir} not found (S1 {split} needs "
                                        f"subjects {[SUBJECTS[i] for i in S1_SUBJECTS[split]]})")
            for seq in sorted(d for d in os.listdir(sdir) if os.path.isdir(os.path.join(sdir, d))):
                mpath = os.path.join(sdir, seq, "meta.yml")
                meta = _read_yaml(mpath)
                side = _need(meta, "mano_sides", mpath)[0]
                if side not in ("right", "left"):
                    raise DataFileError(f"{mpath}: mano_sides[0] = {side!r}, expected 'right' or 'left'")
                n = int(_need(meta, "num_frames", mpath))
                if side == "left" and s.left_hands == "skip":
                    self.excluded += n * len(self.serials)
                    continue
                ycb_ids = _need(meta, "ycb_ids", mpath)
                grasp = int(_need(meta, "ycb_grasp_ind", mpath))
                if not 0 <= grasp < len(ycb_ids) or ycb_ids[grasp] not in YCB_CLASSES:
                    raise DataFileError(f"{mpath}: ycb_grasp_ind {grasp} / ycb_ids {ycb_ids} name no YCB class")
                self.sequences.append({
                    "dir": os.path.join(sdir, seq), "side": side, "grasp": grasp,
                    "obj_id": int(ycb_ids[grasp]), "obj_name": YCB_CLASSES[int(ycb_ids[grasp])],
                    "betas": read_betas(root, _need(meta, "mano_calib", mpath)[0])})
                q = len(self.sequences) - 1
                f, c = np.meshgrid(np.arange(n), np.arange(len(self.serials)))  # camera-major
                mapping.append(np.stack([np.full(f.size, q), c.ravel(), f.ravel()], -1))
        if not mapping:
            raise ValueError(f"DexYCB S1 {split}: no sequences under {root}")
        self.mapping = np.concatenate(mapping).astype(np.int64)  # (N, 3) sequence, camera, frame
        from sgf_jax.data.sources import frames_fingerprint
        self.fingerprint = frames_fingerprint(  # the frames, not their folder
            "dexycb_s1", split, self.serials, [os.path.relpath(q["dir"], root) for q in self.sequences],
            self.mapping)
        from sgf_jax.hands.mano import ManoModel
        sides = sorted({q["side"] for q in self.sequences} | {"right"})
        self.mano = {side: ManoModel(mano_dir=s.mano_dir, side=side, fingertips="manopth",
                                     flat_hand_mean=False, num_pca_comps=45) for side in sides}
        self.hand = self.mano["right"]  # the network's hand template (left hands are mirrored)
        self.hand_faces = self.hand.faces
        self.object_names = dict(YCB_CLASSES)  # obj_id is the YCB class id
        self.objects = YcbObjects(YcbSettings(models_dir=s.models_dir or os.path.join(root, "models"),
                                              cache_dir=s.cache_dir, level=s.obj_level, iters=s.obj_iters))
        self.objects.prepare({q["obj_name"] for q in self.sequences})
        from sgf_jax.geometry.icosphere import icosphere
        self.obj_faces = icosphere(s.obj_level)[1]
        self.bad = BadFrames(f"dexycb_s1/{split}", s.on_bad_frame, s.log_skips)

    @property
    def skipped(self):
        """Counter of skipped frames by reason (this process)."""
        return self.bad.counts

    def __len__(self) -> int:
        return len(self.mapping)

    def __getitem__(self, index: int) -> dict:
        if not 0 <= index < len(self.mapping):
            raise IndexError(f"DexYCB {self.split}: index {index} out of range [0, {len(self.mapping)})")
        return self.bad.guard(self._read, index, index)

    def _read(self, index: int) -> dict:
        qi, ci, fi = (int(x) for x in self.mapping[index])
        q, serial, s = self.sequences[qi], self.serials[ci], self.settings
        d = os.path.join(q["dir"], serial)
        lpath = os.path.join(d, f"labels_{fi:06d}.npz")
        labels = _load_labels(lpath)
        joint_3d = labels["joint_3d"].reshape(21, 3)
        if np.all(joint_3d == -1):
            raise BadFrameError(f"{lpath}: joint_3d is -1 (no hand label)", "invalid_joints")
        pose_m = labels["pose_m"].reshape(51)
        pose_y = labels["pose_y"]
        if pose_y.ndim != 3 or pose_y.shape[1:] != (3, 4) or q["grasp"] >= len(pose_y):
            raise BadFrameError(f"{lpath}: pose_y has shape {pose_y.shape}, expected (num_obj, 3, 4) "
                                f"with object {q['grasp']}", "bad_shape")
        from sgf_jax.io.images import read_uint16_depth
        depth = read_uint16_depth(os.path.join(d, f"aligned_depth_to_color_{fi:06d}.png"), s.image_hw)
        mano = self.mano[q["side"]]
        verts, _ = mano.forward(pose_m[:48], q["betas"], pose_m[48:] * 1000.0, pose_type="pca")
        R, t = pose_y[q["grasp"], :, :3].astype(np.float64), pose_y[q["grasp"], :, 3] * 1000.0
        obj = self.objects.approximation(q["obj_name"]).astype(np.float64) @ R.T + t
        corners = self.objects.corners_rest(q["obj_name"]).astype(np.float64) @ R.T + t
        frame = {"depth": depth, "K": self.K[serial].copy(), "joints": joint_3d * 1000.0,
                 "hand_verts": verts, "obj_verts": obj, "obj_corners": corners}
        mirrored = q["side"] == "left" and s.left_hands == "mirror"
        if mirrored:
            frame = mirror_frame(frame)
        out = {k: np.asarray(v, np.float32) for k, v in frame.items()}
        out.update(obj_id=np.int32(q["obj_id"]), frame_id=np.int64(index), has_hand=np.bool_(True),
                   mirrored=np.bool_(mirrored))
        return out


def _load_labels(path: str) -> dict:
    if not os.path.isfile(path):
        raise BadFrameError(f"{path}: label file not found", "missing_file")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: np.asarray(z[k], np.float64) for k in ("joint_3d", "pose_m", "pose_y")}
    except KeyError as e:
        raise BadFrameError(f"{path}: label key {e} missing (need joint_3d, pose_m, pose_y)", "bad_labels") from e
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise BadFrameError(f"{path}: corrupt label file ({e})", "corrupt_file") from e


def mirror_frame(frame: dict) -> dict:
    """Horizontal mirror of a frame: depth columns reversed, cx -> W-1-cx, x -> -x in 3D."""
    out = dict(frame)
    depth = np.asarray(frame["depth"])
    W = depth.shape[1]
    out["depth"] = depth[:, ::-1].copy()
    K = np.array(frame["K"], np.float64)
    K[0, 2] = (W - 1) - K[0, 2]
    out["K"] = K
    flip = np.array([-1.0, 1.0, 1.0])
    for key in ("joints", "hand_verts", "obj_verts", "obj_corners"):
        out[key] = np.asarray(frame[key], np.float64) * flip
    return out


def _register() -> None:
    from sgf_jax.data.sources import register_source
    register_source("dexycb_s1", DexYcbSource)


_register()
