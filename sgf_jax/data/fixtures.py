"""Tiny datasets in the official on-disk formats, for tests and for trying the readers without
the licensed data: a fake MANO model (MANO's array shapes, a mitten-like mesh), HO-3D v2/v3 trees
(train + evaluation) and DexYCB trees, with depth rendered from the meshes by a z-buffer.

None of this is MANO or real data: the fake hand only has MANO's array layout.
`python -m sgf_jax.data.fixtures --out DIR` writes all of them under DIR.
"""
from __future__ import annotations

import argparse
import os
import pickle

import numpy as np
import yaml
from PIL import Image

from sgf_jax.geometry.camera import OPENGL_TO_OPENCV
from sgf_jax.geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from sgf_jax.hands import joints as J
from sgf_jax.io.files import unwritable_folder
from sgf_jax.io.images import write_ho3d_depth, write_uint16_depth

HW = (480, 640)
K_DEFAULT = np.array([[614.0, 0.0, 320.0], [0.0, 614.0, 240.0], [0.0, 0.0, 1.0]], np.float32)
BOX_NAME = "003_cracker_box"
BOX_SIZE_M = (0.06, 0.08, 0.05)

# ----------------------------------------------------------------------------- fake MANO

# Rest joint targets (metres), MANO order: wrist, index x3, middle x3, little x3, ring x3, thumb x3.
_JOINT_TARGETS = np.array([
    [0.000, 0.000, 0.0],
    [0.090, 0.028, 0.0], [0.120, 0.030, 0.0], [0.142, 0.031, 0.0],
    [0.094, 0.008, 0.0], [0.128, 0.008, 0.0], [0.152, 0.008, 0.0],
    [0.080, -0.034, 0.0], [0.103, -0.036, 0.0], [0.120, -0.037, 0.0],
    [0.090, -0.013, 0.0], [0.122, -0.014, 0.0], [0.145, -0.015, 0.0],
    [0.030, 0.030, 0.0], [0.050, 0.038, 0.0], [0.068, 0.044, 0.0],
])


def _mitten(rings: int = 97, cols: int = 8):
    """Closed ellipsoid 'mitten' along x: 2 + rings * cols = 778 verts, 1552 faces (metres)."""
    theta = np.linspace(0, np.pi, rings + 2)[1:-1]  # (rings,) along x
    phi = np.linspace(0, 2 * np.pi, cols, endpoint=False)
    x = 0.085 - 0.1 * np.cos(theta)  # wrist end at -0.015, tip end at 0.185
    ry, rz = 0.052 * np.sin(theta), 0.016 * np.sin(theta)
    ring = np.stack([np.repeat(x, cols), (ry[:, None] * np.cos(phi)).ravel(),
                     (rz[:, None] * np.sin(phi)).ravel()], -1)
    verts = np.concatenate([[[-0.015, 0, 0]], ring, [[0.185, 0, 0]]])
    idx = lambda r, c: 1 + r * cols + (c % cols)
    faces = [[0, idx(0, c + 1), idx(0, c)] for c in range(cols)]
    for r in range(rings - 1):
        for c in range(cols):
            faces += [[idx(r, c), idx(r, c + 1), idx(r + 1, c)],
                      [idx(r, c + 1), idx(r + 1, c + 1), idx(r + 1, c)]]
    last = len(verts) - 1
    faces += [[idx(rings - 1, c), idx(rings - 1, c + 1), last] for c in range(cols)]
    return verts, np.asarray(faces, np.int64)


def fake_mano_arrays(side: str = "right", seed: int = 0) -> dict:
    """A dict with MANO's keys and shapes (metres), deterministic from `seed`; left = mirrored."""
    rng = np.random.default_rng(seed)
    verts, faces = _mitten()
    faces = faces[14:]  # MANO has 1538 faces (an open wrist): drop the wrist cap and 6 more
    d = np.linalg.norm(verts[:, None] - _JOINT_TARGETS[None], axis=-1)  # (778, 16)
    w = np.exp(-d / 0.012)
    w[w < np.sort(w, axis=1)[:, -3:-2]] = 0.0  # keep the 3 strongest joints per vertex
    weights = w / w.sum(1, keepdims=True)
    reg = np.zeros((16, 778))
    for j in range(16):
        reg[j, np.argsort(d[:, j])[:8]] = 1.0 / 8
    comps, _ = np.linalg.qr(rng.normal(size=(45, 45)))
    arrays = {
        "v_template": verts,
        # smooth (linear in the position) blend shapes, so the surface never gets spiky
        "shapedirs": np.einsum("bij,vj->vib", rng.normal(size=(10, 3, 3)) * 0.03, verts),
        "posedirs": np.einsum("pij,vj->vip", rng.normal(size=(135, 3, 3)) * 0.005, verts),
        "J_regressor": reg,
        "weights": weights,
        "kintree_table": np.stack([np.r_[np.int64(2**32 - 1), J.MANO_PARENTS[1:].astype(np.int64)], np.arange(16)]).astype(np.int64),
        "f": faces.astype(np.uint32),
        "hands_components": comps.T * 0.8,
        "hands_mean": rng.normal(size=45) * 0.1,
        "hands_coeffs": rng.normal(size=(10, 45)),
        "bs_style": "lbs", "bs_type": "lrotmin",
    }
    if side == "left":
        arrays["v_template"] = verts * [-1, 1, 1]
        arrays["shapedirs"] = arrays["shapedirs"] * np.array([-1, 1, 1])[None, :, None]
        arrays["posedirs"] = arrays["posedirs"] * np.array([-1, 1, 1])[None, :, None]
        arrays["f"] = arrays["f"][:, ::-1].copy()
    return arrays


def write_fake_mano(mano_dir: str, sides=("right", "left"), seed: int = 0) -> list[str]:
    """Write MANO_{RIGHT,LEFT}.pkl (plain numpy + scipy.sparse J_regressor, protocol 2)."""
    import scipy.sparse as sp
    os.makedirs(mano_dir, exist_ok=True)
    paths = []
    for side in sides:
        a = fake_mano_arrays(side, seed)
        a["J_regressor"] = sp.csc_matrix(a["J_regressor"])
        path = os.path.join(mano_dir, f"MANO_{side.upper()}.pkl")
        with open(path, "wb") as f:
            pickle.dump(a, f, protocol=2)
        paths.append(path)
    return paths


# ----------------------------------------------------------------------------- meshes and depth

def box_mesh(size=BOX_SIZE_M):
    """Axis-aligned box centred at the origin -> (verts (8, 3), faces (12, 3)), outward winding."""
    import trimesh
    m = trimesh.creation.box(extents=size)
    return np.asarray(m.vertices), np.asarray(m.faces)


def write_obj(path: str, verts, faces) -> None:
    """Wavefront OBJ (as YCB textured_simple.obj: metres, 1-based faces)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.writelines(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in verts)
        f.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)


def zbuffer(meshes, K, hw=HW) -> np.ndarray:
    """Depth (H, W) float32 mm of triangle meshes [(verts (V, 3) mm OpenCV, faces)], 0 = empty.

    Perspective-correct: 1/z is interpolated linearly in the image.
    """
    H, W = hw
    depth = np.full((H, W), np.inf)
    for verts, faces in meshes:
        z = verts[:, 2]
        uv = verts[:, :2] / z[:, None] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        for a, b, c in faces:
            if min(z[a], z[b], z[c]) <= 0:
                continue
            tri = uv[[a, b, c]]
            u0, v0 = np.maximum(np.floor(tri.min(0)).astype(int), 0)
            u1, v1 = np.minimum(np.ceil(tri.max(0)).astype(int), [W - 1, H - 1])
            if u0 > u1 or v0 > v1:
                continue
            vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
            p = np.stack([uu.ravel(), vv.ravel()], -1).astype(np.float64)
            e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
            den = e1[0] * e2[1] - e1[1] * e2[0]
            if abs(den) < 1e-12:
                continue
            q = p - tri[0]
            l1 = (q[:, 0] * e2[1] - q[:, 1] * e2[0]) / den
            l2 = (e1[0] * q[:, 1] - e1[1] * q[:, 0]) / den
            l0 = 1 - l1 - l2
            inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
            if not inside.any():
                continue
            inv_z = l0 / z[a] + l1 / z[b] + l2 / z[c]
            zz = 1.0 / inv_z[inside]
            pu, pv = p[inside, 0].astype(int), p[inside, 1].astype(int)
            np.minimum.at(depth, (pv, pu), zz)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def depth_at(frame: dict, points) -> np.ndarray:
    """The frame's depth (mm) at the pixels of `points` (N, 3) mm; NaN outside the image."""
    from sgf_jax.geometry.camera import project
    uv = np.rint(np.asarray(project(np.asarray(points, np.float64), np.asarray(frame["K"], np.float64))))
    uv = uv.astype(int)
    H, W = frame["depth"].shape
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    out = np.full(len(uv), np.nan)
    out[ok] = frame["depth"][uv[ok, 1], uv[ok, 0]]
    return out


def _min_filter(depth, size):
    from scipy.ndimage import minimum_filter
    return minimum_filter(np.where(depth > 0, depth, np.inf), size=size)


def check_on_depth_surface(frame: dict, hand_thickness_mm: float = 35.0) -> None:
    """Assert that a frame's hand agrees with its depth (for tests of readers on fixture trees).

    Joints lie on or behind the visible surface (the nearest depth in their pixel's 5x5
    neighbourhood, as joints near the silhouette may project onto the object behind), within a
    hand's thickness; vertices are not in front of the depth (3x3: a vertex is up to half a pixel
    from its pixel centre) and at least 30% of those in the image lie on it (visible).
    """
    d = depth_at(frame, frame["joints"])
    near = depth_at(dict(frame, depth=_min_filter(frame["depth"], 5)), frame["joints"])
    z = frame["joints"][:, 2]
    seen = np.isfinite(d) & (d > 0)
    assert seen.sum() >= 15, f"only {seen.sum()} joints project onto measured depth"
    assert np.all(z[seen] >= near[seen] - 2.0), f"joints in front of the surface: {(near - z)[seen]}"
    assert np.all(z[seen] <= d[seen] + hand_thickness_mm), f"joints far behind: {(z - d)[seen]}"
    assert 0.0 <= np.median(z[seen] - d[seen]) <= 20.0
    dv = depth_at(frame, frame["hand_verts"])
    near = depth_at(dict(frame, depth=_min_filter(frame["depth"], 3)), frame["hand_verts"])
    zv = frame["hand_verts"][:, 2]
    sv = np.isfinite(dv) & (dv > 0)
    assert np.all(zv[sv] >= near[sv] - 1.0), "hand vertices in front of the depth surface"
    assert np.mean(np.abs(zv[sv] - dv[sv]) < 1.0) > 0.3, "too few hand vertices on the depth surface"


def _fake_hand(model, rng, trans_mm):
    """A random mildly bent pose -> (pose (48,), betas (10,), verts mm, joints mm canonical)."""
    pose = np.zeros(48, np.float32)
    pose[:3] = rng.normal(size=3) * 0.15
    pose[3:] = rng.normal(size=45) * 0.08
    betas = (rng.normal(size=10) * 0.5).astype(np.float32)
    verts, joints = model(pose, betas, np.asarray(trans_mm, np.float32))
    return pose, betas, verts, joints


def _scene(rng, hand_center_mm):
    """Object pose near the hand: axis-angle (3,), translation mm (3,), OpenCV."""
    obj_rot = (rng.normal(size=3) * 0.3).astype(np.float64)
    obj_t = np.asarray(hand_center_mm) + [rng.uniform(-20, 20), 70.0, rng.uniform(10, 30)]
    return obj_rot, obj_t


def store_box_approximation(models_dir: str, cache_dir: str, level: int = 4) -> str:
    """Cache the fixture box's sphere approximation without registering: the icosphere's
    vertices pushed radially onto the box surface (exact for a box). -> the cache file."""
    from sgf_jax.data.ycb import YcbObjects, YcbSettings
    from sgf_jax.geometry.icosphere import icosphere
    d = icosphere(level)[0].astype(np.float64)
    half = np.asarray(BOX_SIZE_M) * 1000.0 / 2
    t = np.min(half / np.maximum(np.abs(d), 1e-12), axis=1)  # ray length to the box surface
    objects = YcbObjects(YcbSettings(models_dir=models_dir, cache_dir=cache_dir, level=level))
    return objects.store(BOX_NAME, d * t[:, None])


# ----------------------------------------------------------------------------- HO-3D

def write_ho3d_tree(root: str, mano_dir: str, version: int = 3, train_seqs=("ABF10", "MC1"),
                    frames_per_seq: int = 2, eval_seqs=("SM1",), seed: int = 0) -> dict:
    """HO-3D layout: ROOT/{train,evaluation}/SEQ/{rgb,depth,meta}/NNNN.{jpg,png,pkl},
    ROOT/{train,evaluation}.txt; YCB models at ROOT/../YCB_Video_Models/models/NAME/.

    Coordinates are OpenGL metres, joints in the HO-3D order, as in the release. The last frame of
    the first train sequence has None fields (a failed frame). Returns {frame key: ground truth}.
    """
    from sgf_jax.hands.mano import ManoModel
    rng = np.random.default_rng(seed)
    model = ManoModel(mano_dir=mano_dir, side="right", fingertips="ho3d", flat_hand_mean=True)
    bv, bf = box_mesh()
    models_dir = os.path.join(os.path.dirname(os.path.abspath(root)), "YCB_Video_Models", "models")
    write_obj(os.path.join(models_dir, BOX_NAME, "textured_simple.obj"), bv, bf)
    gl = OPENGL_TO_OPENCV.astype(np.float64)  # its own inverse
    truth, lists = {}, {"train": [], "evaluation": []}
    for split, seqs in (("train", train_seqs), ("evaluation", eval_seqs)):
        for seq in seqs:
            for sub in ("rgb", "depth", "meta"):
                os.makedirs(os.path.join(root, split, seq, sub), exist_ok=True)
            for n in range(frames_per_seq):
                name = f"{n:04d}"
                trans = np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), rng.uniform(480, 560)])
                pose, betas, verts, joints = _fake_hand(model, rng, trans)
                obj_rot, obj_t = _scene(rng, verts.mean(0))
                R = axis_angle_to_matrix(obj_rot)
                obj_verts = bv * 1000.0 @ R.T + obj_t
                corners_rest = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) \
                    * np.asarray(BOX_SIZE_M) / 2
                corners = corners_rest * 1000.0 @ R.T + obj_t
                depth = zbuffer([(verts.astype(np.float64), model.faces), (obj_verts, bf)], K_DEFAULT)
                write_ho3d_depth(os.path.join(root, split, seq, "depth", name + ".png"), depth)
                Image.fromarray(np.zeros(HW + (3,), np.uint8)).save(
                    os.path.join(root, split, seq, "rgb", name + ".jpg" if version == 3 else name + ".png"))
                # HO-3D stores the object pose in OpenGL: R_gl = F R_cv, t_gl = F t_cv (metres).
                R_gl = gl @ R
                meta = {
                    "camMat": K_DEFAULT.astype(np.float64),
                    "objRot": matrix_to_axis_angle(R_gl).reshape(3, 1),
                    "objTrans": (gl @ obj_t) / 1000.0,
                    "objCorners3D": (corners @ gl) / 1000.0,
                    "objCorners3DRest": corners_rest,
                    "objName": BOX_NAME, "objLabel": 1,
                }
                if split == "train":
                    # MANO(handPose, handBeta, handTrans) gives the OpenGL-frame mesh.
                    meta.update({
                        "handPose": _gl_pose(pose), "handBeta": betas.astype(np.float64),
                        "handTrans": _gl_trans(model, pose, betas, trans) / 1000.0,
                        "handJoints3D": (J.canonical_to_ho3d(joints) @ gl) / 1000.0,
                    })
                    if version == 3:
                        meta["handVertContact"] = np.zeros(778, bool)
                    if seq == train_seqs[0] and n == frames_per_seq - 1:
                        for k in ("handPose", "handJoints3D", "handTrans"):
                            meta[k] = None
                        truth_entry = None
                    else:
                        truth_entry = {"verts": verts, "joints": joints, "obj_verts_box": obj_verts,
                                       "corners": corners, "depth": depth}
                else:
                    meta["handJoints3D"] = (gl @ joints[0]) / 1000.0
                    meta["handBoundingBox"] = np.array([100, 100, 300, 300], np.float64)
                    truth_entry = {"wrist": joints[0], "corners": corners, "depth": depth,
                                   "verts": verts, "joints": joints}
                with open(os.path.join(root, split, seq, "meta", name + ".pkl"), "wb") as f:
                    pickle.dump(meta, f, protocol=2)
                lists[split].append(f"{seq}/{name}")
                truth[f"{split}/{seq}/{name}"] = truth_entry
    for split, names in lists.items():
        with open(os.path.join(root, f"{split}.txt"), "w") as f:
            f.write("\n".join(names) + "\n")
    return truth


def _gl_pose(pose_cv):
    """Global rotation for the OpenGL frame: R_gl = F R_cv (the hand's own axes unchanged)."""
    out = np.asarray(pose_cv, np.float64).copy()
    out[:3] = matrix_to_axis_angle(OPENGL_TO_OPENCV @ axis_angle_to_matrix(out[:3]))
    return out


def _gl_trans(model, pose_cv, betas, trans_cv_mm):
    """handTrans (mm, OpenGL) so that MANO(pose_gl, betas, t_gl) = F MANO(pose_cv, betas, t_cv).

    MANO rotates about the wrist rest joint j0: v = R (x - j0) + j0 + t, so with R_gl = F R_cv
    the OpenGL translation is F (j0 + t_cv) - j0.
    """
    j0 = (model.joint_regressor[0] @ (model.arrays.v_template + model.arrays.shapedirs @ betas)) * 1000.0
    return OPENGL_TO_OPENCV @ (j0 + trans_cv_mm) - j0


# ----------------------------------------------------------------------------- DexYCB

DEXYCB_SUBJECTS = ("20200709-subject-01", "20200813-subject-02", "20200820-subject-03",
                   "20200903-subject-04", "20200908-subject-05", "20200918-subject-06",
                   "20200928-subject-07", "20201002-subject-08", "20201015-subject-09",
                   "20201022-subject-10")
DEXYCB_SERIALS = ("836212060125", "839512060362", "840412060917", "841412060263",
                  "932122060857", "932122060861", "932122061900", "932122062010")


def write_dexycb_tree(root: str, mano_dir: str, subjects=tuple(range(10)), serials=(0,), frames=None,
                      left_subject: int = 7, seed: int = 0) -> dict:
    """DexYCB layout: ROOT/SUBJECT/SEQ/{meta.yml, SERIAL/{color,aligned_depth_to_color,labels}_N},
    ROOT/calibration/{intrinsics/SERIAL_640x480.yml, mano_CALIB/mano.yml}, ROOT/models/NAME/.

    One sequence per subject, `frames[subject index]` frames (default 2 for subjects 0 and 6,
    1 otherwise); `left_subject`'s hand is a left hand. The last frame of the first subject has
    joint_3d = -1 (invalid). OpenCV metres, as released. Returns {frame key: truth}.
    """
    frames = frames or {i: 2 if i in (0, 6) else 1 for i in range(10)}
    from sgf_jax.hands.mano import ManoModel
    rng = np.random.default_rng(seed)
    bv, bf = box_mesh()
    write_obj(os.path.join(root, "models", BOX_NAME, "textured_simple.obj"), bv, bf)
    for s in serials:
        p = os.path.join(root, "calibration", "intrinsics", f"{DEXYCB_SERIALS[s]}_640x480.yml")
        os.makedirs(os.path.dirname(p), exist_ok=True)
        k = K_DEFAULT
        with open(p, "w") as f:
            yaml.safe_dump({"color": {"fx": float(k[0, 0]), "fy": float(k[1, 1]), "ppx": float(k[0, 2]),
                                      "ppy": float(k[1, 2])},
                            "depth": {"fx": 380.0, "fy": 380.0, "ppx": 320.0, "ppy": 240.0}}, f)
    truth = {}
    for si in subjects:
        subject = DEXYCB_SUBJECTS[si]
        side = "left" if si == left_subject else "right"
        calib = f"{subject}_{side}"
        betas = (rng.normal(size=10) * 0.5).astype(np.float32)
        cdir = os.path.join(root, "calibration", f"mano_{calib}")
        os.makedirs(cdir, exist_ok=True)
        with open(os.path.join(cdir, "mano.yml"), "w") as f:
            yaml.safe_dump({"betas": betas.astype(float).tolist()}, f)
        model = ManoModel(mano_dir=mano_dir, side=side, fingertips="manopth", flat_hand_mean=False)
        seq = os.path.join(root, subject, "20200709_141754")
        os.makedirs(seq, exist_ok=True)
        n_frames = frames[si]
        with open(os.path.join(seq, "meta.yml"), "w") as f:
            yaml.safe_dump({"serials": [DEXYCB_SERIALS[s] for s in serials], "num_frames": n_frames,
                            "ycb_ids": [2, 5], "ycb_grasp_ind": 0, "mano_sides": [side],
                            "mano_calib": [calib]}, f)
        for s in serials:
            sdir = os.path.join(seq, DEXYCB_SERIALS[s])
            os.makedirs(sdir, exist_ok=True)
            for n in range(n_frames):
                pca = np.zeros(51, np.float32)
                pca[:3] = rng.normal(size=3) * 0.15
                pca[3:48] = rng.normal(size=45) * 0.2
                pca[48:] = [rng.uniform(-0.04, 0.04), rng.uniform(-0.03, 0.03), rng.uniform(0.48, 0.56)]
                verts, joints = model.forward(pca[:48], betas, pca[48:] * 1000.0, pose_type="pca")
                obj_rot, obj_t = _scene(rng, verts.mean(0))
                R = axis_angle_to_matrix(obj_rot)
                obj_verts = bv * 1000.0 @ R.T + obj_t
                other = bv * 1000.0 + [150.0, 150.0, 900.0]  # a second, not grasped object
                depth = zbuffer([(verts.astype(np.float64), model.faces), (obj_verts, bf),
                                 (other, bf)], K_DEFAULT)
                write_uint16_depth(os.path.join(sdir, f"aligned_depth_to_color_{n:06d}.png"), depth)
                Image.fromarray(np.zeros(HW + (3,), np.uint8)).save(os.path.join(sdir, f"color_{n:06d}.jpg"))
                pose_y = np.zeros((2, 3, 4), np.float32)
                pose_y[0, :, :3], pose_y[0, :, 3] = R, obj_t / 1000.0
                pose_y[1, :, :3], pose_y[1, :, 3] = np.eye(3), [0.15, 0.15, 0.9]
                joint_3d = (joints / 1000.0)[None].astype(np.float32)
                invalid = si == subjects[0] and n == n_frames - 1
                if invalid:
                    joint_3d[:] = -1
                np.savez(os.path.join(sdir, f"labels_{n:06d}.npz"),
                         seg=np.zeros(HW, np.uint8), pose_y=pose_y, pose_m=pca[None],
                         joint_3d=joint_3d, joint_2d=np.zeros((1, 21, 2), np.float32))
                truth[f"{subject}/{DEXYCB_SERIALS[s]}/{n}"] = None if invalid else {
                    "verts": verts, "joints": joints, "obj_verts_box": obj_verts, "side": side,
                    "depth": depth}
    return truth


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="directory to write mano/, HO3D_v3/, DexYCB/ into")
    a = p.parse_args(argv)
    why = unwritable_folder(a.out)
    if why:
        raise SystemExit(f"error: --out {a.out}: {why}")
    mano = os.path.join(a.out, "mano")
    write_fake_mano(mano)
    write_ho3d_tree(os.path.join(a.out, "HO3D_v3"), mano)
    write_dexycb_tree(os.path.join(a.out, "DexYCB"), mano, serials=tuple(range(8)))  # all 8 cameras
    cache = os.path.join(a.out, "cache", "ycb")  # = default_cache_dir() with SGF_JAX_CACHE=OUT/cache
    store_box_approximation(os.path.join(a.out, "YCB_Video_Models", "models"), cache)
    store_box_approximation(os.path.join(a.out, "DexYCB", "models"), cache)
    print(f"wrote fake MANO, HO3D_v3 and DexYCB fixtures under {a.out}; use "
          f"SGF_JAX_MANO_DIR={mano} SGF_JAX_CACHE={os.path.join(a.out, 'cache')} (the object approximations are cached there)")


if __name__ == "__main__":
    main()
