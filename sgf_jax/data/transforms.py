"""The source-agnostic transform chain: frame -> crop record -> example (numpy, vectorised).

Two stages, so the expensive, augmentation-independent part can be stored in shards:

1. `crop_frame(frame, cfg)`: back-project the depth with K, pick the reference point, keep the
   points inside the cube and normalise everything to the cube frame. The result (a "crop record")
   holds `points_q (N, 3) int16` (cube frame * 32767) and the targets in the cube frame, before any
   augmentation. This is what `prepare` writes to ArrayRecord shards.
2. `make_example(crop, cfg, hand_sampler, obj_sampler, rng)`: augmentation (SPEC 1: scale U[0.8, 1.2),
   rotation U[-40, 40) deg about the view axis z, translation U[-4, 4) PoseNet voxels; one similarity
   map applied to the points and to every target), V_D at the PoseNet grid G and the VoxelNet grid g,
   separable heatmap factors at g, hand / object surface-voxel targets at g from dense surface
   samples of the full meshes (occluded parts included). Output schema: docs/interfaces.md
   ("examples") plus `_nan_pixels` and `_few_points`, counters the pipeline pops (`STAT_KEYS`).

`Transform` composes both for a grain map; a frame that cannot become an example (too few points
in the crop: `EmptyCropError`; NaN depth under `on_nan='raise'`: `FrameError`) raises, or (too few
points, under `on_empty='skip'`) becomes a skip marker `{'_skipped': 1, ...}` that the pipeline counts and drops;
under `on_empty='keep'` it becomes an example from the points there are (none, possibly), flagged
`_few_points` (benchmark submissions need a prediction for every frame).
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np

from sgf_jax.data import raster
from sgf_jax.geometry import camera, heatmaps, voxels

QUANT = 32767.0  # cube-frame points travel as int16: p_norm * QUANT (0.003 mm at cube 200 mm)
STAT_KEYS = ("_skipped", "_reason", "_nan_pixels", "_few_points")


class FrameError(ValueError):
    """A frame that cannot become an example (names the frame and the reason)."""


class EmptyCropError(FrameError):
    """Fewer than `min_points` points inside the cube (skipped instead under on_empty='skip')."""


@dataclasses.dataclass(frozen=True)
class TransformConfig:
    """Settings of the transform chain.

    pose_grid: G, the PoseNet input grid (paper 88, tiny 32); a multiple of 2.
    shape_grid: g, the VoxelNet / heatmap grid; None = G // 2.
    cube_mm: edge of the crop cube (SPEC 1: 200 mm).
    center: 'auto' (the frame's `center` if it has one, else (wrist + mean corners) / 2),
      'wrist_corners' (always the latter) or 'frame' (the frame must carry `center`).
    augment: SPEC 1 augmentation (training only; off at evaluation).
    scale_range, rot_deg, trans_voxels: augmentation ranges; translation in PoseNet voxels.
    sigma: heatmap sigma in cells of g.
    min_points: fewer points inside the cube -> the frame is bad (`on_empty`).
    on_empty: 'raise' (FrameError), 'skip' (marker, counted by the pipeline) or 'keep' (an example
      from the points there are, flagged `_few_points` and counted: every frame gets a prediction).
    on_nan: 'missing' (NaN depth = no measurement, counted per frame) or 'raise'.
    surface_spacing: surface-sample spacing for the shape targets, in cells of g.
    """
    pose_grid: int = 88
    shape_grid: int | None = None
    cube_mm: float = 200.0
    center: str = "auto"
    augment: bool = False
    scale_range: tuple[float, float] = (0.8, 1.2)
    rot_deg: float = 40.0
    trans_voxels: float = 4.0
    sigma: float = heatmaps.SIGMA
    min_points: int = 64
    on_empty: str = "raise"
    on_nan: str = "missing"
    surface_spacing: float = 0.5

    def __post_init__(self):
        if self.pose_grid <= 0 or self.pose_grid % 2:
            raise ValueError(f"TransformConfig.pose_grid: expected a positive even int, got {self.pose_grid}")
        if self.shape_grid is not None and self.shape_grid <= 0:
            raise ValueError(f"TransformConfig.shape_grid: expected > 0, got {self.shape_grid}")
        if self.cube_mm <= 0:
            raise ValueError(f"TransformConfig.cube_mm: expected > 0, got {self.cube_mm}")
        _check_choice("center", self.center, ("auto", "wrist_corners", "frame"))
        _check_choice("on_empty", self.on_empty, ("raise", "skip", "keep"))
        _check_choice("on_nan", self.on_nan, ("missing", "raise"))

    @property
    def g(self) -> int:
        """The VoxelNet / heatmap grid."""
        return self.shape_grid or self.pose_grid // 2


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"TransformConfig.{name}: expected one of {choices}, got {value!r}")


# ---------------------------------------------------------------- stage 1: frame -> crop record

def reference_point(frame, mode: str = "auto") -> np.ndarray:
    """(3,) float32 mm: the frame's `center`, or (wrist + mean(obj_corners)) / 2 (SPEC 1)."""
    if mode == "frame" or (mode == "auto" and frame.get("center") is not None):
        if frame.get("center") is None:
            raise FrameError(f"frame {frame.get('frame_id')}: center='frame' but it has no 'center'")
        return np.asarray(frame["center"], np.float32).reshape(3)
    joints = np.asarray(frame["joints"], np.float32)
    corners = np.asarray(frame["obj_corners"], np.float32)
    return ((joints[0] + corners.mean(axis=0)) / 2.0).astype(np.float32)


def _cube_window(shape, K, center, half):
    """Pixel window (v0, v1, u0, u1) that holds the projection of the cube center +- half."""
    z = max(center[2] - half, 1.0)  # nearest face: the widest projection
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = cx + fx * (center[0] + np.array([-half, half])) / z
    v = cy + fy * (center[1] + np.array([-half, half])) / z
    u0, u1 = int(np.clip(np.floor(u.min()) - 1, 0, shape[1])), int(np.clip(np.ceil(u.max()) + 2, 0, shape[1]))
    v0, v1 = int(np.clip(np.floor(v.min()) - 1, 0, shape[0])), int(np.clip(np.ceil(v.max()) + 2, 0, shape[0]))
    return v0, v1, u0, u1


def crop_frame(frame: dict, cfg: TransformConfig) -> dict:
    """Frame (docs/interfaces.md "frames") -> crop record (cube frame, no augmentation).

    Raises EmptyCropError on too few points in the cube, FrameError on NaN depth (on_nan='raise').
    """
    fid = frame.get("frame_id")
    depth = np.asarray(frame["depth"], np.float32)
    K = np.asarray(frame["K"], np.float32)
    if depth.ndim != 2:
        raise FrameError(f"frame {fid}: depth expected (H, W), got shape {depth.shape}")
    center = reference_point(frame, cfg.center)
    half = np.float32(cfg.cube_mm / 2.0)
    v0, v1, u0, u1 = _cube_window(depth.shape, K, center, half)
    window = depth[v0:v1, u0:u1]
    nan = np.isnan(window)
    num_nan = int(nan.sum())
    if num_nan and cfg.on_nan == "raise":
        raise FrameError(f"frame {fid}: {num_nan} NaN depth pixels in the crop (on_nan='raise')")
    K_win = K.copy()
    K_win[0, 2] -= u0
    K_win[1, 2] -= v0
    points = camera.depth_to_points(window, K_win)  # (N, 3) mm; NaN / 0 dropped as missing
    p = voxels.crop(points, center, np.float32(cfg.cube_mm))  # (N', 3) cube frame
    few = len(p) < cfg.min_points
    if few and cfg.on_empty != "keep":
        raise EmptyCropError(f"frame {fid}: {len(p)} points in the {cfg.cube_mm:g} mm cube around "
                         f"{np.round(center, 1).tolist()} mm, min_points = {cfg.min_points}")
    has_hand = bool(frame.get("has_hand", True))
    norm = functools.partial(voxels.normalize, center_mm=center, cube_mm=np.float32(cfg.cube_mm))
    f32 = lambda key: norm(np.asarray(frame[key], np.float32)).astype(np.float32)
    return {
        "points_q": np.round(p * QUANT).astype(np.int16),
        "hand_verts": f32("hand_verts"), "obj_verts": f32("obj_verts"),
        "joints": f32("joints"), "corners": f32("obj_corners"),
        "center": center, "cube": np.float32(cfg.cube_mm),
        "obj_id": np.int32(frame["obj_id"]), "frame_id": np.int64(fid if fid is not None else -1),
        "has_hand": np.bool_(has_hand), "_nan_pixels": np.int32(num_nan),
        "_few_points": np.int32(few),
    }


# ---------------------------------------------------------------- stage 2: crop record -> example

def sample_augmentation(cfg: TransformConfig, rng: np.random.Generator):
    """-> (A (3, 3), t (3,)) float32: p' = A p + t in the cube frame (identity when augment is off).

    A = s Rz(theta), s ~ U[scale_range), theta ~ U[-rot_deg, rot_deg) about the view axis,
    t ~ U[-trans_voxels, trans_voxels)^3 PoseNet voxels (2 / G cube units each).
    Draw order: s, theta, t (so a given rng state always gives the same map).
    """
    if not cfg.augment:
        return np.eye(3, dtype=np.float32), np.zeros(3, np.float32)
    s = rng.uniform(*cfg.scale_range)
    theta = np.deg2rad(rng.uniform(-cfg.rot_deg, cfg.rot_deg))
    t = rng.uniform(-cfg.trans_voxels, cfg.trans_voxels, size=3) * (2.0 / cfg.pose_grid)
    c, sn = np.cos(theta), np.sin(theta)
    R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
    return (s * R).astype(np.float32), t.astype(np.float32)


class MeshSampler:
    """Dense surface samples of a fixed-topology triangle mesh (faces (F, 3)), vertices vary.

    Adaptive per edge and per face: an edge of length l gets n_e = ceil(l / spacing) steps (n_e - 1
    points strictly inside it), a face the interior points of a barycentric grid with n_f = ceil(its
    longest edge / spacing) steps (capped at max_steps); with the vertices, every sample is within
    about `spacing` of its neighbours and no point is repeated. Long thin triangles (a procedural
    hand's fingers) get many samples, small ones (a dense icosphere) none beyond their vertices.
    """

    def __init__(self, faces, max_steps: int = 16):
        self.faces = np.asarray(faces, np.int64)
        e = np.sort(self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # (3F, 2)
        if len(e):
            self.edges, inverse = np.unique(e, axis=0, return_inverse=True)  # (E, 2)
            self.face_edges = inverse.reshape(-1, 3)  # (F, 3) edge index of each face side
        else:
            self.edges, self.face_edges = np.zeros((0, 2), np.int64), np.zeros((0, 3), np.int64)
        self.max_steps = max_steps

    def __call__(self, verts, spacing: float) -> np.ndarray:
        """(V, 3) vertices -> (M, 3) float32 surface samples: the vertices, then the edge points
        (edge by edge), then the face-interior points (face by face). Compiled: data/raster.py."""
        verts = np.asarray(verts, np.float32)
        if not len(self.edges):
            return verts
        return raster.surface_samples(verts, self.edges, self.faces, self.face_edges, spacing, self.max_steps)


def _to_grid_affine(A, t, grid, scale=1.0):
    """(M (3, 3), b (3,)) with grid coords = p @ M + b for p' = A (scale p) + t (voxels.to_grid)."""
    half = np.float32(grid / 2.0)
    return (A.T * (half * np.float32(scale))).astype(np.float32), ((t + 1.0) * half).astype(np.float32)


def make_example(crop: dict, cfg: TransformConfig, hand_sampler: MeshSampler,
                 obj_sampler: MeshSampler, rng: np.random.Generator | None = None) -> dict:
    """Crop record -> example (docs/interfaces.md "examples"); rng needed when cfg.augment."""
    if cfg.augment and rng is None:
        raise ValueError("make_example: cfg.augment is on but no rng was passed")
    G, g = cfg.pose_grid, cfg.g
    A, t = sample_augmentation(cfg, rng)
    q = crop["points_q"]  # (N, 3) int16: cube frame * QUANT
    M, b = _to_grid_affine(A, t, G, 1.0 / QUANT)
    if G == 2 * g:  # the g-grid V_D from the same coordinates (one voxel of g = 2^3 voxels of G)
        vd_pose, vd_shape = raster.occupancy_affine(q, M, b, G, half=True)
    else:
        vd_pose = raster.occupancy_affine(q, M, b, G)
        vd_shape = raster.occupancy_affine(q, *_to_grid_affine(A, t, g, 1.0 / QUANT), g)
    aug = lambda x: (np.asarray(x, np.float32) @ A.T + t).astype(np.float32)
    hand_verts, obj_verts = aug(crop["hand_verts"]), aug(crop["obj_verts"])
    joints, corners = aug(crop["joints"]), aug(crop["corners"])
    spacing = cfg.surface_spacing * 2.0 / g  # cells of g -> cube units
    surface = lambda sampler, v: raster.occupancy_cube(sampler(v, spacing), g)
    vox_obj = surface(obj_sampler, obj_verts)
    if bool(crop["has_hand"]):
        vox_hand = surface(hand_sampler, hand_verts)
    else:
        vox_hand = np.zeros_like(vox_obj)
    return {
        "vd_pose": vd_pose, "vd_shape": vd_shape,
        "hm_hand_factors": heatmaps.gaussian_factors(joints, g, cfg.sigma),
        "hm_obj_factors": heatmaps.gaussian_factors(corners, g, cfg.sigma),
        "vox_hand": vox_hand, "vox_obj": vox_obj,
        "hand_verts": hand_verts, "obj_verts": obj_verts, "joints": joints, "corners": corners,
        "center": np.asarray(crop["center"], np.float32), "cube": np.float32(crop["cube"]),
        "obj_id": np.int32(crop["obj_id"]), "frame_id": np.int64(crop["frame_id"]),
        "has_hand": np.bool_(crop["has_hand"]),
        "_nan_pixels": np.int32(crop.get("_nan_pixels", 0)),
        "_few_points": np.int32(crop.get("_few_points", 0)),
    }


def skip_marker(frame_id, reason: str, announced: bool = False) -> dict:
    """What a skipped frame becomes under on_empty='skip' (dropped and counted by the pipeline).
    ``announced``: its maker has logged it (a dataset's bad frame: bad_frames.BadFrames), so the
    pipeline counts it without a warning of its own (``_skipped`` 2, else 1)."""
    return {"_skipped": np.int32(2 if announced else 1), "_reason": reason,
            "frame_id": np.int64(frame_id if frame_id is not None else -1)}


class Transform:
    """record -> example for a grain map: frames go through both stages, crop records through the second.

    `kind` = 'frame' (sources yielding frames: synth, ho3d, dexycb) or 'crop' (ShardSource).
    """

    def __init__(self, cfg: TransformConfig, hand_faces, obj_faces, kind: str = "frame"):
        if kind not in ("frame", "crop"):
            raise ValueError(f"Transform.kind: expected 'frame' or 'crop', got {kind!r}")
        self.cfg, self.kind = cfg, kind
        self.hand_sampler, self.obj_sampler = MeshSampler(hand_faces), MeshSampler(obj_faces)

    def __call__(self, record: dict, rng: np.random.Generator | None = None) -> dict:
        if "_skipped" in record:  # the source itself skipped the frame (e.g. unreadable labels)
            return record
        try:
            crop = crop_frame(record, self.cfg) if self.kind == "frame" else record
            if self.kind == "crop" and int(crop.get("_few_points", 0)) and self.cfg.on_empty != "keep":
                # a shard prepared with --on-empty keep: this reader's on_empty decides, as for frames
                raise EmptyCropError(f"frame {int(crop['frame_id'])}: {len(crop['points_q'])} points "
                                     f"in its crop, fewer than the shards' min_points (kept by "
                                     f"prepare --on-empty keep; data.on_empty={self.cfg.on_empty!r})")
        except EmptyCropError as e:
            if self.cfg.on_empty == "skip":
                return skip_marker(record.get("frame_id"), str(e))
            raise
        return make_example(crop, self.cfg, self.hand_sampler, self.obj_sampler, rng)
