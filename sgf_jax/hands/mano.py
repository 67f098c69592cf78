"""MANO hand layer without chumpy: shape and pose blend shapes, joint regression, LBS.

The user supplies MANO_RIGHT.pkl / MANO_LEFT.pkl (the MANO licence forbids redistribution). They
are read with the restricted unpickler of `sgf_jax.io.pickles`, from `ManoSettings.mano_dir` or
the `SGF_JAX_MANO_DIR` environment variable (the folder itself or its `models/` subfolder).

`ManoModel(...)(pose (..., 48), betas (..., 10), trans (..., 3) mm)` -> verts (..., 778, 3) mm and
joints (..., 21, 3) mm in the canonical order (sgf_jax.hands.joints); numpy in, numpy out; jnp in,
jnp out (jit and vmap friendly: the model arrays are constants, the batch dims broadcast).
Pose conventions (as manopth): `pose_type='axis_angle'` takes 16 x 3 axis-angle, root first;
`pose_type='pca'` takes 3 global + num_pca_comps coefficients on `hands_components`. With
`flat_hand_mean=False` the file's `hands_mean` (45,) is added to the 15 finger rotations in both
cases (DexYCB pose_m), with True the pose is relative to the flat hand (HO-3D handPose).
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import NamedTuple

import numpy as np

from sgf_jax.geometry._xp import array_namespace
from sgf_jax.geometry.rotations import axis_angle_to_matrix
from sgf_jax.hands.joints import MANO_PARENTS, mano16_to_canonical
from sgf_jax.io.files import DataFileError
from sgf_jax.io.pickles import load_mano_pickle, to_numpy

ENV_VAR = "SGF_JAX_MANO_DIR"
NUM_VERTS, NUM_FACES, NUM_BETAS, NUM_MANO_JOINTS = 778, 1538, 10, 16

# Fingertip vertex ids, thumb, index, middle, ring, little.
FINGERTIPS = {
    "ho3d": {"right": (744, 333, 444, 555, 672), "left": (744, 333, 444, 555, 672)},
    "manopth": {"right": (745, 317, 444, 556, 673), "left": (745, 317, 445, 556, 673)},
}

_EXPECTED_SHAPES = {
    "v_template": (NUM_VERTS, 3),
    "shapedirs": (NUM_VERTS, 3, NUM_BETAS),
    "posedirs": (NUM_VERTS, 3, 9 * (NUM_MANO_JOINTS - 1)),
    "J_regressor": (NUM_MANO_JOINTS, NUM_VERTS),
    "weights": (NUM_VERTS, NUM_MANO_JOINTS),
    "kintree_table": (2, NUM_MANO_JOINTS),
    "f": (NUM_FACES, 3),
    "hands_components": (45, 45),
    "hands_mean": (45,),
}

_WHERE_TO_GET = (
    "MANO cannot ship with sgf_jax (its licence forbids redistribution). Register at "
    "https://mano.is.tue.mpg.de, download mano_v1_2.zip, and put models/MANO_RIGHT.pkl and "
    f"models/MANO_LEFT.pkl into a folder; then set {ENV_VAR}=that folder, or give it to the "
    "command: --config.data.mano_path=FOLDER (or its MANO_RIGHT.pkl) for train / evaluate / "
    "prepare / show with a config, --arg mano_dir=FOLDER with --source; in Python, mano_dir=.")


class ManoFileError(FileNotFoundError):
    """The MANO pickle is missing."""


class ManoArrays(NamedTuple):
    """MANO model arrays, metres, float32 (faces/parents int32).

    v_template (778, 3); shapedirs (778, 3, 10); posedirs (778, 3, 135); J_regressor (16, 778);
    weights (778, 16); parents (16,) with parents[0] = -1; faces (1538, 3);
    hands_components (45, 45) rows = PCA components; hands_mean (45,).
    """
    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray


@dataclasses.dataclass(frozen=True)
class ManoSettings:
    """Where MANO lives and how poses are read.

    mano_dir: folder with MANO_{RIGHT,LEFT}.pkl (or its models/ subfolder); None -> $SGF_JAX_MANO_DIR.
    side: 'right' or 'left'. fingertips: 'ho3d' (744/333/444/555/672) or 'manopth'.
    flat_hand_mean: True = poses relative to the flat hand; False adds hands_mean.
    num_pca_comps: PCA coefficients used by pose_type='pca' (1..45).
    """
    mano_dir: str | None = None
    side: str = "right"
    fingertips: str = "ho3d"
    flat_hand_mean: bool = True
    num_pca_comps: int = 45

    def __post_init__(self):
        if self.side not in ("right", "left"):
            raise ValueError(f"mano side: expected 'right' or 'left', got {self.side!r}")
        if self.fingertips not in FINGERTIPS:
            raise ValueError(f"mano fingertips: expected one of {sorted(FINGERTIPS)}, got {self.fingertips!r}")
        if not 1 <= self.num_pca_comps <= 45:
            raise ValueError(f"mano num_pca_comps: expected 1..45, got {self.num_pca_comps}")


def find_mano_file(side: str = "right", mano_dir: str | None = None) -> str:
    """Path of MANO_{RIGHT,LEFT}.pkl; raises ManoFileError saying where to get and put it."""
    name = f"MANO_{side.upper()}.pkl"
    root = mano_dir_from_path(mano_dir if mano_dir is not None else os.environ.get(ENV_VAR))
    if root is None:
        raise ManoFileError(f"{name}: no MANO folder given (mano_dir is unset and so is ${ENV_VAR}). "
                            + _WHERE_TO_GET)
    candidates = [os.path.join(root, name), os.path.join(root, "models", name)]
    for c in candidates:
        if os.path.isfile(c):
            return c
    raise ManoFileError(f"{name} not found (looked at {', '.join(candidates)}). " + _WHERE_TO_GET)


def _array(raw: dict, key: str, path: str) -> np.ndarray:
    if key not in raw:
        raise DataFileError(f"{path}: MANO key {key!r} missing (expected shape {_EXPECTED_SHAPES[key]})")
    arr = to_numpy(raw[key])
    if arr.shape != _EXPECTED_SHAPES[key]:
        raise DataFileError(f"{path}: MANO key {key!r} has shape {arr.shape}, expected {_EXPECTED_SHAPES[key]}")
    return arr


@functools.lru_cache(maxsize=8)
def load_mano_arrays(path: str) -> ManoArrays:
    """Read and validate one MANO pickle -> ManoArrays (cached by path)."""
    raw = load_mano_pickle(path)
    a = {k: _array(raw, k, path) for k in _EXPECTED_SHAPES}
    parents = a["kintree_table"][0].astype(np.int64)
    parents[0] = -1  # the file stores 2**32 - 1 for the root
    if not np.array_equal(parents, MANO_PARENTS):
        raise DataFileError(f"{path}: MANO kintree_table parents {parents.tolist()} differ from "
                            f"the MANO tree {MANO_PARENTS.tolist()}")
    f32 = lambda k: np.ascontiguousarray(a[k], np.float32)
    return ManoArrays(
        v_template=f32("v_template"), shapedirs=f32("shapedirs"), posedirs=f32("posedirs"),
        J_regressor=f32("J_regressor"), weights=f32("weights"), parents=parents.astype(np.int32),
        faces=np.ascontiguousarray(a["f"], np.int32), hands_components=f32("hands_components"),
        hands_mean=f32("hands_mean"))


def lbs(m: ManoArrays, full_pose, betas, xp):
    """MANO forward in metres.

    full_pose (..., 48) actual joint rotations (axis-angle, root first); betas (..., 10).
    Returns verts (..., 778, 3) and the 16 posed joints (..., 16, 3), metres, no translation.
    """
    dt = full_pose.dtype
    c = lambda a: xp.asarray(a, dtype=dt)
    v_shaped = c(m.v_template) + xp.einsum("vcb,...b->...vc", c(m.shapedirs), betas)  # (..., V, 3)
    J = xp.einsum("jv,...vc->...jc", c(m.J_regressor), v_shaped)  # (..., 16, 3) rest joints
    R = axis_angle_to_matrix(full_pose.reshape(full_pose.shape[:-1] + (NUM_MANO_JOINTS, 3)), xp)
    feat = (R[..., 1:, :, :] - xp.eye(3, dtype=dt)).reshape(R.shape[:-3] + (-1,))  # (..., 135)
    v_posed = v_shaped + xp.einsum("vcp,...p->...vc", c(m.posedirs), feat)
    rots, trans = [R[..., 0, :, :]], [J[..., 0, :]]  # world rotation / position per joint
    for i in range(1, NUM_MANO_JOINTS):
        p = int(m.parents[i])
        rots.append(rots[p] @ R[..., i, :, :])
        trans.append(trans[p] + xp.einsum("...ab,...b->...a", rots[p], J[..., i, :] - J[..., p, :]))
    G_R = xp.stack(rots, axis=-3)  # (..., 16, 3, 3)
    G_t = xp.stack(trans, axis=-2)  # (..., 16, 3) posed joints
    A_t = G_t - xp.einsum("...jab,...jb->...ja", G_R, J)  # rest-pose offset removed
    w = c(m.weights)
    T_R = xp.einsum("vj,...jab->...vab", w, G_R)  # (..., V, 3, 3)
    T_t = xp.einsum("vj,...ja->...va", w, A_t)  # (..., V, 3)
    verts = xp.einsum("...vab,...vb->...va", T_R, v_posed) + T_t
    return verts, G_t


class ManoModel:
    """The MANO layer behind the HandModel interface (sgf_jax/hands/base.py).

    name 'mano'; num_verts 778; faces (1538, 3) int32; template_verts (778, 3) float32 mm (the
    mean shape at rest); joint_regressor (16, 778) float32; num_betas 10; side; tip_vertex_ids (5,) thumb..little.
    """

    name = "mano"
    num_betas = NUM_BETAS

    def __init__(self, settings: ManoSettings | None = None, **kwargs):
        self.settings = settings if settings is not None else ManoSettings(**kwargs)
        s = self.settings
        self.path = find_mano_file(s.side, s.mano_dir)
        self.arrays = load_mano_arrays(self.path)
        self.side = s.side
        self.num_verts = NUM_VERTS
        self.faces = self.arrays.faces
        self.template_verts = self.arrays.v_template * np.float32(1000.0)
        self.joint_regressor = self.arrays.J_regressor
        self.tip_vertex_ids = np.asarray(FINGERTIPS[s.fingertips][s.side], np.int32)
        mean = self.arrays.hands_mean if not s.flat_hand_mean else np.zeros(45, np.float32)
        self._finger_mean = mean  # (45,) added to the finger rotations

    def full_pose(self, pose, pose_type: str = "axis_angle"):
        """(..., 48) axis-angle or (..., 3 + num_pca_comps) PCA -> (..., 48) actual rotations."""
        xp = array_namespace(pose)
        pose = xp.asarray(pose, dtype=xp.float32) if xp is np else pose
        n = self.settings.num_pca_comps
        if pose_type == "axis_angle":
            if pose.shape[-1] != 48:
                raise ValueError(f"axis-angle pose: expected (..., 48), got {pose.shape}")
            fingers = pose[..., 3:]
        elif pose_type == "pca":
            if pose.shape[-1] != 3 + n:
                raise ValueError(f"PCA pose: expected (..., {3 + n}) = 3 global + {n} coefficients, "
                                 f"got {pose.shape}")
            comps = xp.asarray(self.arrays.hands_components[:n], dtype=pose.dtype)  # (n, 45)
            fingers = pose[..., 3:] @ comps
        else:
            raise ValueError(f"pose_type: expected 'axis_angle' or 'pca', got {pose_type!r}")
        fingers = fingers + xp.asarray(self._finger_mean, dtype=pose.dtype)
        return xp.concatenate([pose[..., :3], fingers], axis=-1)

    def forward(self, pose, betas, trans, pose_type: str = "axis_angle"):
        """-> verts (..., 778, 3) mm, joints (..., 21, 3) mm canonical; trans (..., 3) in mm."""
        xp = array_namespace(pose, betas, trans)
        if xp is np:
            pose, betas, trans = (np.asarray(a, np.float32) for a in (pose, betas, trans))
        if betas.shape[-1] != NUM_BETAS or trans.shape[-1] != 3:
            raise ValueError(f"betas (..., 10) and trans (..., 3) expected, got {betas.shape}, {trans.shape}")
        full = self.full_pose(pose, pose_type)
        verts_m, joints_m = lbs(self.arrays, full, betas.astype(full.dtype), xp)
        t = trans.astype(full.dtype)[..., None, :]
        verts = verts_m * 1000.0 + t
        joints16 = joints_m * 1000.0 + t
        tips = verts[..., self.tip_vertex_ids, :]
        return verts, mano16_to_canonical(joints16, tips)

    def __call__(self, pose, shape, trans):
        """HandModel interface: pose (..., 48) axis-angle, shape (..., 10), trans (..., 3) mm."""
        return self.forward(pose, shape, trans, "axis_angle")


def mano_dir_from_path(path: str | None) -> str | None:
    """A config's MANO path (the folder, or a MANO_*.pkl inside it) -> the folder; '' / None -> None."""
    if not path:
        return None
    return os.path.dirname(path) if path.endswith(".pkl") else path


def build(mano_path: str | None = None, **kwargs) -> ManoModel:
    """Registry entry point: ManoModel(ManoSettings(**kwargs)); `mano_path` (a folder or a
    MANO_*.pkl in it, as configs give it) sets mano_dir."""
    if mano_path:
        kwargs["mano_dir"] = mano_dir_from_path(mano_path)
    return ManoModel(ManoSettings(**kwargs))


def _register() -> None:
    from sgf_jax.hands import register_hand_model
    register_hand_model("mano", build)


_register()


def mano_source_kwargs(kwargs: dict) -> dict:
    """A data source's keyword arguments with a config's `mano_path` (a folder or MANO_*.pkl)
    turned into `mano_dir`."""
    kwargs = dict(kwargs)
    if "mano_path" in kwargs:
        path = kwargs.pop("mano_path")
        kwargs["mano_dir"] = mano_dir_from_path(path) or kwargs.get("mano_dir")
    return kwargs
