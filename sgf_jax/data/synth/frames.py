"""SynthFrames: the synthetic frame source, a pure function of (config, split, index).

Frame contents follow docs/interfaces.md ("frames"). Per index: a numpy Generator seeded by
(seed, split code, index), no global state, so a frame is bitwise identical on every call, in any
process. Scene: object at 300-800 mm in a random orientation, a hand grasping it (grasp.py), an
optional table plane, depth by ray casting + sensor noise (render.py).
"""
import numpy as np

from sgf_jax.data.synth.config import SPLIT_CODES, SynthConfig
from sgf_jax.data.synth.grasp import penetration_depth, sample_grasp
from sgf_jax.data.synth.render import LABEL_HAND, LABEL_OBJECT, render_depth, sensor_noise
from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.geometry.rotations import matrix_to_axis_angle
from sgf_jax.hands import get_hand_model
from sgf_jax.hands.procedural import local_to_pose
from sgf_jax.objects.library import get_object, sphere_vertices, split_object_ids

_FRAME_ID_STRIDE = 10 ** 10  # frame_id = split code * stride + index
OBJECT_ROTATIONS = ("uniform", "fixed")  # SynthConfig.object_rotation


def random_rotation(rng):
    """A uniformly random rotation matrix (3, 3) from a unit quaternion."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class SynthFrames:
    """Random-access synthetic frames: `len(src)`, `src[i] -> frame dict` (docs/interfaces.md).

    Attributes: hand_faces (F, 3) int32, obj_faces (icosphere faces at cfg.sphere_level),
    hand_model_name, hand_template (V, 3) mm, object_ids (the split's objects), K (3, 3).
    """

    def __init__(self, cfg: SynthConfig = SynthConfig(), split: str = "train"):
        if split not in SPLIT_CODES:
            raise ValueError(f"SynthFrames: split {split!r}, expected one of {sorted(SPLIT_CODES)}")
        if cfg.object_rotation not in OBJECT_ROTATIONS:
            raise ValueError(f"SynthConfig.object_rotation: {cfg.object_rotation!r}, expected one of "
                             f"{OBJECT_ROTATIONS}")
        if cfg.width < 16 or cfg.height < 16:
            raise ValueError(f"SynthConfig: image {cfg.width} x {cfg.height} pixels, expected at "
                             f"least 16 x 16 (width x height)")
        if cfg.hand_model != "procedural":
            raise ValueError(f"SynthConfig.hand_model: the synthetic grasps need the procedural "
                             f"hand (its joint limits and links), got {cfg.hand_model!r}")
        self.cfg, self.split = cfg, split
        self.hand = get_hand_model(cfg.hand_model)
        self.hand_model_name = self.hand.name
        self.hand_faces = self.hand.faces
        self.hand_template = self.hand.template_verts
        self.obj_faces = icosphere(cfg.sphere_level)[1]
        self.object_ids = split_object_ids(cfg.split_objects(split))
        self.K = cfg.intrinsics()
        self._sphere = None  # object id -> (V, 3) sphere-topology shape, built on first use

    def __len__(self):
        return self.cfg.split_size(self.split)

    def _sphere_verts(self, obj_id):
        if self._sphere is None:
            shapes = sphere_vertices(self.object_ids.tolist(), self.cfg.sphere_level,
                                     self.cfg.sphere_iters, self.cfg.sphere_method)
            self._sphere = dict(zip(self.object_ids.tolist(), shapes))
        return self._sphere[obj_id]

    def rng(self, index):
        return np.random.default_rng([self.cfg.seed, SPLIT_CODES[self.split], index])

    def scene(self, index):
        """-> dict of the frame's scene before rendering (object pose, grasp, hand mesh, ...)."""
        if not 0 <= index < len(self):
            raise IndexError(f"SynthFrames[{self.split}]: index {index} outside [0, {len(self)})")
        cfg, rng = self.cfg, self.rng(index)
        obj_id = int(self.object_ids[rng.integers(len(self.object_ids))])
        obj = get_object(obj_id)
        rot_o = random_rotation(rng)  # drawn either way: 'fixed' keeps the rest of the stream
        if cfg.object_rotation == "fixed":
            rot_o = np.eye(3)
        z = rng.uniform(*cfg.distance_mm)
        xy = rng.uniform(-cfg.lateral_frac, cfg.lateral_frac, 2) * z
        t_o = np.array([xy[0], xy[1], z])
        cam_dir = rot_o.T @ (-t_o / np.linalg.norm(t_o))  # towards the camera, object frame
        grasp = sample_grasp(rng, self.hand, obj, cam_dir, cfg)
        rot_h = rot_o @ grasp.rot  # hand root rotation, camera frame
        pose = np.asarray(local_to_pose(grasp.local)).copy()
        pose[:3] = np.asarray(matrix_to_axis_angle(rot_h))
        # the hand relative to the object centre, camera axes; then move the scene into view
        rel_verts, _ = self.hand(pose, grasp.shape, rot_o @ grasp.trans)
        t_o = self._place_in_view(rng, np.concatenate([rel_verts, obj.corners @ rot_o.T]), t_o)
        trans = rot_o @ grasp.trans + t_o
        hand_verts, joints = self.hand(pose, grasp.shape, trans)
        obj_verts = obj.mesh.vertices @ rot_o.T + t_o
        return dict(rng=rng, obj=obj, obj_id=obj_id, rot_o=rot_o, t_o=t_o, grasp=grasp,
                    pose=pose, trans=trans, hand_verts=hand_verts, joints=joints,
                    obj_mesh_verts=obj_verts)

    def _place_in_view(self, rng, rel_points, t_o, tries=20, margin=0.03):
        """Object centre (3,) such that rel_points + centre project inside the image (with a
        margin); t_o is kept if it already works, else redrawn (depth in cfg.distance_mm)."""
        cfg, K = self.cfg, self.K.astype(np.float64)
        lo = np.array([margin * cfg.width, margin * cfg.height])
        hi = np.array([cfg.width, cfg.height]) - 1.0 - lo

        def fits(t):
            p = rel_points + t
            if (p[:, 2] < 50.0).any():
                return False
            uv = p[:, :2] / p[:, 2:] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
            return bool((uv >= lo).all() and (uv <= hi).all())

        for i in range(tries + 1):
            if fits(t_o):
                return t_o
            z = rng.uniform(*cfg.distance_mm)
            t_o = np.array([*(rng.uniform(-cfg.lateral_frac, cfg.lateral_frac, 2) * z), z])
        # fallback: far end of the range, scene centred on the optical axis
        z = cfg.distance_mm[1]
        ray = np.array([(cfg.width / 2 - K[0, 2]) / K[0, 0], (cfg.height / 2 - K[1, 2]) / K[1, 1]])
        t_o = np.array([*(ray * z), z]) - np.array([*rel_points[:, :2].mean(0), 0.0])
        return t_o

    def _table(self, rng, points):
        """A plane below hand and object, seen from above at 20-60 degrees: (normal, offset)."""
        tilt = np.deg2rad(rng.uniform(20.0, 60.0))
        normal = np.array([0.0, -np.cos(tilt), -np.sin(tilt)])  # up (-y) and towards the camera
        yaw = rng.uniform(-0.3, 0.3)
        c, s = np.cos(yaw), np.sin(yaw)
        normal = np.array([c * normal[0] - s * normal[1], s * normal[0] + c * normal[1], normal[2]])
        offset = (points @ normal).min() - rng.uniform(5.0, 60.0)
        return normal, offset

    def render(self, sc):
        """Scene dict -> (clean Rendered, depth with noise or clean per cfg.noise)."""
        cfg, rng = self.cfg, sc["rng"]
        table = None
        if rng.random() < cfg.table_prob:
            table = self._table(rng, np.concatenate([sc["hand_verts"], sc["obj_mesh_verts"]]))
        parts = [(sc["hand_verts"], self.hand_faces, LABEL_HAND),
                 (sc["obj_mesh_verts"], sc["obj"].mesh.faces, LABEL_OBJECT)]
        clean = render_depth(parts, self.K, cfg.height, cfg.width, table, cfg.max_range_mm)
        depth = sensor_noise(rng, clean, cfg) if cfg.noise else clean.depth.copy()
        return clean, depth

    def __getitem__(self, index):
        index = int(index)
        sc = self.scene(index)
        _, depth = self.render(sc)
        obj = sc["obj"]
        corners = obj.corners.astype(np.float64) @ sc["rot_o"].T + sc["t_o"]
        sphere = self._sphere_verts(sc["obj_id"]).astype(np.float64) @ sc["rot_o"].T + sc["t_o"]
        joints = np.asarray(sc["joints"], np.float32)
        return {
            "depth": depth,
            "K": self.K.copy(),
            "joints": joints,
            "hand_verts": np.asarray(sc["hand_verts"], np.float32),
            "obj_verts": sphere.astype(np.float32),
            "obj_corners": corners.astype(np.float32),
            "obj_id": np.int32(sc["obj_id"]),
            "frame_id": np.int64(SPLIT_CODES[self.split] * _FRAME_ID_STRIDE + index),
            "hand_pose": sc["pose"].astype(np.float32),
            "hand_shape": np.asarray(sc["grasp"].shape, np.float32),
            "hand_trans": np.asarray(sc["trans"], np.float32),
            "center": ((joints[0] + corners.mean(0)) / 2.0).astype(np.float32),
            "has_hand": np.bool_(True),
        }

    def penetration(self, index):
        """-> (max depth, mean depth over penetrating vertices, count, closest hand-object
        distance) of frame `index`, mm (the last is <= 0 when touching or penetrating)."""
        sc = self.scene(index)
        v_obj = (sc["hand_verts"] - sc["t_o"]) @ sc["rot_o"]
        return penetration_depth(v_obj, sc["obj"]) + (float(sc["obj"].sdf(v_obj).min()),)


def penetration_stats(frames, indices):
    """Penetration and contact over `indices` of a SynthFrames, mm: mean and median over frames of
    the deepest hand-vertex penetration, share of frames deeper than 2 mm, share of frames with
    the hand within 2 mm of the object surface (contact)."""
    rows = np.array([frames.penetration(int(i)) for i in indices])
    depths, closest = rows[:, 0], rows[:, 3]
    return dict(mean_max_mm=float(depths.mean()), median_max_mm=float(np.median(depths)),
                frac_over_2mm=float((depths > 2.0).mean()),
                frac_contact_2mm=float((closest < 2.0).mean()), num_frames=len(depths))
