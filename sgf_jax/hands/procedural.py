"""A procedural articulated right hand with MANO's kinematic tree (SPEC 9).

Rest frame (mm): wrist joint at the origin, fingers along +y, palm facing +z, thumb on the +x side
(a right hand seen from its palm side). 16 joints in MANO order (0 wrist, 1-3 index, 4-6 middle,
7-9 little, 10-12 ring, 13-15 thumb) + 5 fingertips -> 21 keypoints in the canonical order.

Mesh: 6 closed, watertight tubes with a fixed topology (palm: a rounded-rectangle tube capped at
both ends; each finger: a tapered elliptical tube, capped flat at its base, which sits inside the
palm, and by a half-ellipsoid at its tip). The parts are not welded: each part is watertight, the
union interpenetrates at the finger bases (buried surface a few mm inside the palm). 780 vertices,
1536 faces (MANO: 778 / 1538). Skinning: linear blend with weights that blend over 8 mm across
each joint; no pose blend shapes (MANO has them, this hand does not).

Joint regressor: joint k = the mean of the vertex ring cut through joint k. All vertices of a ring
share their skinning weights, so the regressed joints equal the kinematic joints in every pose.
Pose: (..., 48) axis-angle in the rest frame's axes (MANO convention). Joint limits are given per
joint in an anatomical frame (flexion, twist, abduction axes); see `pose_to_local`,
`local_to_pose`, `clamp_pose`.
"""
import dataclasses

import numpy as np

from sgf_jax.hands.base import array_namespace, lbs
from sgf_jax.hands.joints import MANO_PARENTS, mano16_to_canonical

NUM_JOINTS16 = 16
NUM_BETAS = 3  # overall scale, finger length, thickness
_RING_FINGER = 10  # vertices per finger ring (even: a ring's centroid is its centre)
_RING_PALM = 24
_BLEND_MM = 8.0  # skinning blend width across a joint
_BASE_INSET_MM = 8.0  # finger tube starts this far before its first joint (inside the palm)
# shape vector units: beta 1.0 = +5 % overall scale, +6 % finger length, +8 % thickness
_BETA_STEPS = (0.05, 0.06, 0.08)


@dataclasses.dataclass(frozen=True)
class FingerSpec:
    """One finger (or the thumb) in the rest frame.

    joints: its three MANO joint ids (MCP, PIP, DIP; thumb: CMC, MCP, IP).
    base: rest position of its first joint, mm. direction: unit pointing to the tip.
    flex_toward: the side it flexes toward (orthogonalised against direction).
    lengths: bone lengths joint1->joint2, joint2->joint3, joint3->tip, mm.
    radius: (half-width, half-thickness) at its base, mm; taper: radius factor at the tip.
    """
    name: str
    joints: tuple
    base: tuple
    direction: tuple
    flex_toward: tuple
    lengths: tuple
    radius: tuple
    taper: float


# Bone lengths from SPEC 9; middle: 98 + 45 + 27 + 18 = 188 mm wrist -> tip.
FINGERS = (
    FingerSpec("index", (1, 2, 3), (27.0, 93.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0),
               (40.0, 23.0, 16.0), (9.0, 8.0), 0.75),
    FingerSpec("middle", (4, 5, 6), (8.0, 98.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0),
               (45.0, 27.0, 18.0), (9.3, 8.2), 0.75),
    FingerSpec("little", (7, 8, 9), (-29.0, 82.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0),
               (33.0, 19.0, 16.0), (7.6, 6.8), 0.78),
    FingerSpec("ring", (10, 11, 12), (-11.0, 93.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0),
               (42.0, 26.0, 18.0), (8.6, 7.7), 0.76),
    FingerSpec("thumb", (13, 14, 15), (20.0, 22.0, 4.0), (0.62, 0.72, 0.30), (-1.0, 0.0, 0.8),
               (46.0, 32.0, 22.0), (11.0, 10.0), 0.78),
)
TIP_ORDER = ("thumb", "index", "middle", "ring", "little")  # MANO-style tip order

# Joint limits (rad) per joint in its anatomical frame: rows (flexion, twist, abduction) =
# rotation about (e1, e2, e3); e2 points along the bone, e3 toward the flexion side.
_DEG = np.pi / 180.0
_FINGER_LIMITS = np.array([
    [[-20, 90], [-8, 8], [-18, 18]],  # MCP
    [[0, 110], [-4, 4], [-4, 4]],  # PIP
    [[0, 80], [-4, 4], [-4, 4]],  # DIP
], np.float64) * _DEG
_THUMB_LIMITS = np.array([
    [[-25, 60], [-30, 30], [-60, 30]],  # CMC, two main degrees of freedom (+ some twist)
    [[-15, 70], [-8, 8], [-12, 12]],  # MCP
    [[-20, 85], [-4, 4], [-4, 4]],  # IP
], np.float64) * _DEG


def _finger_frame(spec):
    """-> (3, 3) columns e1 (flexion axis), e2 (along the finger), e3 (flexion side)."""
    e2 = np.asarray(spec.direction, np.float64)
    e2 /= np.linalg.norm(e2)
    e3 = np.asarray(spec.flex_toward, np.float64)
    e3 = e3 - e3.dot(e2) * e2
    e3 /= np.linalg.norm(e3)
    e1 = np.cross(e2, e3)
    return np.stack([e1, e2, e3], axis=1)


def _joint_frames_and_limits():
    frames = np.tile(np.eye(3), (NUM_JOINTS16, 1, 1))
    limits = np.tile(np.array([-np.inf, np.inf]), (NUM_JOINTS16, 3, 1))
    for spec in FINGERS:
        frames[list(spec.joints)] = _finger_frame(spec)
        limits[list(spec.joints)] = _THUMB_LIMITS if spec.name == "thumb" else _FINGER_LIMITS
    return frames, limits


JOINT_FRAMES, JOINT_LIMITS = _joint_frames_and_limits()  # (16, 3, 3), (16, 3, 2) [low, high]


def pose_to_local(pose):
    """(..., 48) MANO-convention axis-angle -> (..., 16, 3) per-joint (flexion, twist, abduction)."""
    xp = array_namespace(pose)
    aa = pose.reshape(pose.shape[:-1] + (NUM_JOINTS16, 3))
    return xp.einsum("kji,...kj->...ki", xp.asarray(JOINT_FRAMES, aa.dtype), aa)


def local_to_pose(local):
    """(..., 16, 3) per-joint (flexion, twist, abduction) -> (..., 48) MANO-convention axis-angle."""
    xp = array_namespace(local)
    aa = xp.einsum("kij,...kj->...ki", xp.asarray(JOINT_FRAMES, local.dtype), local)
    return aa.reshape(local.shape[:-2] + (NUM_JOINTS16 * 3,))


def clamp_local(local):
    """Clamp (..., 16, 3) anatomical joint angles to JOINT_LIMITS (the root is free)."""
    xp = array_namespace(local)
    lim = xp.asarray(JOINT_LIMITS, local.dtype)
    return xp.clip(local, lim[..., 0], lim[..., 1])


def clamp_pose(pose):
    """Clamp a (..., 48) pose to the natural joint limits (root rotation untouched)."""
    return local_to_pose(clamp_local(pose_to_local(pose)))


def within_limits(pose, tol=1e-5):
    """(..., 48) -> (...,) bool: every joint angle inside JOINT_LIMITS (+ tol rad)."""
    local = np.asarray(pose_to_local(np.asarray(pose, np.float64)))
    ok = (local >= JOINT_LIMITS[..., 0] - tol) & (local <= JOINT_LIMITS[..., 1] + tol)
    return ok.all(axis=(-1, -2))


def _ring(center, ax, az, rx, rz, n, power=2.0):
    """n points of a superellipse |x/rx|^p + |z/rz|^p = 1 around `center` in the (ax, az) plane."""
    t = 2.0 * np.pi * np.arange(n) / n
    c, s = np.cos(t), np.sin(t)
    e = 2.0 / power
    x = rx * np.sign(c) * np.abs(c) ** e
    z = rz * np.sign(s) * np.abs(s) ** e
    return center + x[:, None] * ax + z[:, None] * az


def _tube_faces(start, num_rings, n):
    """Faces joining num_rings consecutive rings of n vertices starting at vertex `start`."""
    i = np.arange(num_rings - 1)[:, None]
    k = np.arange(n)[None, :]
    a = start + i * n + k
    b = start + i * n + (k + 1) % n
    c, d = a + n, b + n
    quads = np.stack([np.stack([a, d, b], -1), np.stack([a, c, d], -1)], 2)  # (R-1, n, 2, 3)
    return quads.reshape(-1, 3)


def _fan(center, ring_start, n, reverse):
    k = np.arange(n)
    f = np.stack([np.full(n, center), ring_start + (k + 1) % n, ring_start + k], -1)
    return f[:, ::-1] if reverse else f


def _build_palm():
    """-> verts (P, 3), faces, per-vertex thickness direction (for the thickness beta)."""
    ys = [0.0, 14.0, 30.0, 48.0, 66.0, 80.0, None]  # None: the knuckle line, per vertex
    half_w = [31.0, 35.0, 39.0, 41.0, 41.5, 41.5, 41.5]
    half_t = [12.0, 14.0, 15.0, 14.5, 13.5, 12.5, 11.0]
    mcp_x = np.array([f.base[0] for f in FINGERS[:4]])
    mcp_y = np.array([f.base[1] for f in FINGERS[:4]])
    order = np.argsort(mcp_x)
    rings = []
    for y, w, t in zip(ys, half_w, half_t):
        ring = _ring(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), w, t,
                     _RING_PALM, power=3.0)
        if y is None:  # top edge follows the knuckles, 3 mm above each MCP
            ring[:, 1] = np.interp(ring[:, 0], mcp_x[order], mcp_y[order]) + 3.0
        else:
            ring[:, 1] = y
        rings.append(ring)
    rings = np.concatenate(rings)
    num = len(rings)
    top_center = rings[-_RING_PALM:].mean(0)
    verts = np.concatenate([rings, np.zeros((1, 3)), top_center[None]])  # bottom, top centres
    faces = np.concatenate([
        _tube_faces(0, len(ys), _RING_PALM),
        _fan(num, 0, _RING_PALM, reverse=True),
        _fan(num + 1, num - _RING_PALM, _RING_PALM, reverse=False),
    ])
    thick_dir = np.zeros_like(verts)
    thick_dir[:, 2] = verts[:, 2]
    return verts, faces, thick_dir


def _build_finger(spec, start):
    """-> verts, faces, axial coordinate s per vertex, radial offsets, ring id of each joint."""
    frame = _finger_frame(spec)
    e1, e2, e3 = frame[:, 0], frame[:, 1], frame[:, 2]
    l1, l2, l3 = spec.lengths
    length = l1 + l2 + l3
    rx0, rz0 = spec.radius
    rx_tip, rz_tip = rx0 * spec.taper, rz0 * spec.taper
    s_body = [-_BASE_INSET_MM, 0.0, l1 / 3, 2 * l1 / 3, l1, l1 + l2 / 2, l1 + l2, l1 + l2 + 0.3 * l3]
    cap_len = rz_tip  # the tip is a half-ellipsoid this long
    cap_angles = np.deg2rad([0.0, 30.0, 55.0, 75.0])
    base = np.asarray(spec.base, np.float64)
    rings, s_all, radial = [], [], []

    def add_ring(s, rx, rz):
        ring = _ring(base + s * e2, e1, e3, rx, rz, _RING_FINGER)
        rings.append(ring)
        s_all.append(np.full(_RING_FINGER, s))
        radial.append(ring - (base + s * e2))

    for s in s_body:
        f = 1.0 - (1.0 - spec.taper) * np.clip(s / length, 0.0, 1.0)
        add_ring(s, rx0 * f, rz0 * f)
    for a in cap_angles:
        add_ring(length - cap_len + cap_len * np.sin(a), rx_tip * np.cos(a), rz_tip * np.cos(a))
    num_rings = len(rings)
    rings = np.concatenate(rings)
    n_ring = len(rings)
    verts = np.concatenate([rings, (base - _BASE_INSET_MM * e2)[None], (base + length * e2)[None]])
    s_all = np.concatenate(s_all + [[-_BASE_INSET_MM, length]])
    radial = np.concatenate(radial + [np.zeros((2, 3))])
    faces = np.concatenate([
        _tube_faces(0, num_rings, _RING_FINGER),
        _fan(n_ring, 0, _RING_FINGER, reverse=True),
        _fan(n_ring + 1, n_ring - _RING_FINGER, _RING_FINGER, reverse=False),
    ]) + start
    joint_rings = {spec.joints[0]: 1, spec.joints[1]: 4, spec.joints[2]: 6}  # ring index
    return verts, faces, s_all, radial, joint_rings


def _finger_weights(spec, s):
    """(n,) axial coordinates -> (n, 16) skinning weights over wrist + the finger's 3 bones."""
    bounds = np.array([0.0, spec.lengths[0], spec.lengths[0] + spec.lengths[1]])
    f = np.clip((s[:, None] - bounds[None]) / _BLEND_MM + 0.5, 0.0, 1.0)  # (n, 3) decreasing
    w = np.zeros((len(s), NUM_JOINTS16))
    w[:, 0] = 1.0 - f[:, 0]
    w[:, spec.joints[0]] = f[:, 0] - f[:, 1]
    w[:, spec.joints[1]] = f[:, 1] - f[:, 2]
    w[:, spec.joints[2]] = f[:, 2]
    return w


def _orient_outward(verts, faces):
    """Flip a closed part's faces if its signed volume is negative."""
    tri = verts[faces]
    vol = np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    return faces if vol > 0 else faces[:, ::-1]


@dataclasses.dataclass(frozen=True)
class _Mesh:
    template: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    shapedirs: np.ndarray  # (V, 3, 2) finger length, thickness (before the overall scale)
    weights: np.ndarray  # (V, 16)
    regressor: np.ndarray  # (16, V)
    tip_ids: np.ndarray  # (5,) thumb, index, middle, ring, little
    part: np.ndarray  # (V,) 0 palm, 1 + index into FINGERS


def _build_mesh():
    pv, pf, p_thick = _build_palm()
    verts, faces = [pv], [_orient_outward(pv, pf)]
    len_dirs, thick_dirs = [np.zeros_like(pv)], [p_thick]
    weights = [np.tile(np.eye(NUM_JOINTS16)[0], (len(pv), 1))]
    part = [np.zeros(len(pv), np.int32)]
    ring_members, tips = {0: np.arange(_RING_PALM)}, {}
    start = len(pv)
    for i, spec in enumerate(FINGERS):
        fv, ff, s, radial, joint_rings = _build_finger(spec, start)
        e2 = _finger_frame(spec)[:, 1]
        verts.append(fv)
        faces.append(_orient_outward(np.concatenate(verts), ff))
        len_dirs.append(s[:, None] * e2[None])
        thick_dirs.append(radial)
        weights.append(_finger_weights(spec, s))
        part.append(np.full(len(fv), i + 1, np.int32))
        for j, r in joint_rings.items():
            ring_members[j] = start + r * _RING_FINGER + np.arange(_RING_FINGER)
        tips[spec.name] = start + len(fv) - 1
        start += len(fv)
    template = np.concatenate(verts)
    regressor = np.zeros((NUM_JOINTS16, len(template)))
    for j, members in ring_members.items():
        regressor[j, members] = 1.0 / len(members)
    shapedirs = np.stack([np.concatenate(len_dirs), np.concatenate(thick_dirs)], -1)
    return _Mesh(template.astype(np.float32), np.concatenate(faces).astype(np.int32),
                 shapedirs.astype(np.float32), np.concatenate(weights).astype(np.float32),
                 regressor.astype(np.float32), np.array([tips[n] for n in TIP_ORDER], np.int32),
                 np.concatenate(part))


class ProceduralHand:
    """The procedural right hand; implements `sgf_jax.hands.base.HandModel`.

    `hand(pose (..., 48), shape (..., 3), trans (..., 3))` -> (verts (..., 780, 3) mm,
    joints (..., 21, 3) mm, canonical order); numpy in -> numpy out, jnp in -> jnp out (jit-able).
    shape = (overall scale, finger length, thickness) in units of 5 % / 6 % / 8 %; 0 = mean hand.
    """

    name = "procedural"
    num_betas = NUM_BETAS
    side = "right"

    def __init__(self):
        mesh = _build_mesh()
        self.template_verts = mesh.template
        self.faces = mesh.faces
        self.shapedirs = mesh.shapedirs
        self.weights = mesh.weights
        self.joint_regressor = mesh.regressor
        self.tip_vertex_ids = mesh.tip_ids
        self.vertex_part = mesh.part  # 0 palm, 1 + index into FINGERS
        self.vertex_bone = np.argmax(mesh.weights, axis=1).astype(np.int32)  # dominant joint
        self.num_verts = len(mesh.template)
        self.parents = MANO_PARENTS

    def shaped(self, shape):
        """(..., 3) shape -> (..., V, 3) rest-pose vertices, mm."""
        xp = array_namespace(shape)
        dt = shape.dtype
        steps = xp.asarray(_BETA_STEPS, dt)
        b = shape * steps  # (..., 3)
        v = xp.asarray(self.template_verts, dt) + xp.einsum(
            "vik,...k->...vi", xp.asarray(self.shapedirs, dt), b[..., 1:])
        return v * (1.0 + b[..., :1, None])

    def rest_joints(self, shape):
        """(..., 3) shape -> (..., 16, 3) rest-pose MANO joints (regressed; exact ring centres)."""
        xp = array_namespace(shape)
        v = self.shaped(shape)
        return xp.einsum("jv,...vi->...ji", xp.asarray(self.joint_regressor, v.dtype), v)

    def __call__(self, pose, shape, trans):
        xp = array_namespace(pose, shape, trans)
        pose, shape, trans = (xp.asarray(a) for a in (pose, shape, trans))
        for field, a, n in (("pose", pose, 48), ("shape", shape, NUM_BETAS), ("trans", trans, 3)):
            if a.shape[-1:] != (n,):
                raise ValueError(f"ProceduralHand: {field} expected (..., {n}), got {a.shape}")
        batch = xp.broadcast_shapes(pose.shape[:-1], shape.shape[:-1], trans.shape[:-1])
        pose = xp.broadcast_to(pose, batch + (48,))
        shape = xp.broadcast_to(shape, batch + (NUM_BETAS,))
        trans = xp.broadcast_to(trans, batch + (3,))
        v_shaped = self.shaped(shape)
        j_rest = xp.einsum("jv,...vi->...ji", xp.asarray(self.joint_regressor, v_shaped.dtype),
                           v_shaped)
        aa = pose.reshape(pose.shape[:-1] + (NUM_JOINTS16, 3))
        verts, joints16 = lbs(v_shaped, j_rest, aa, self.weights, self.parents)
        verts = verts + trans[..., None, :]
        joints16 = joints16 + trans[..., None, :]
        tips = verts[..., self.tip_vertex_ids, :]
        return verts, mano16_to_canonical(joints16, tips)


_MODEL = None


def procedural_hand():
    """The shared ProceduralHand instance (its arrays are built once per process)."""
    global _MODEL
    if _MODEL is None:
        _MODEL = ProceduralHand()
    return _MODEL
