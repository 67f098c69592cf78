"""Grasp sampler: a hand placed palm-first on an object, fingers closed until contact.

Everything here runs in the object's frame (mm). Procedure (GraspIt-style auto-grasp):
1. Pick a surface point by area whose normal faces the camera (not from behind the object), the
   most central of three candidates (any point after repeated failures); the palm faces it,
   fingers roughly across the object's long axis, at a small gap.
2. Pre-shape: fingers slightly flexed, thumb opposed. Back the hand off until palm and fingers
   are clear of the object (or try another point).
3. Close in steps: every free joint flexes by its rate; when a link of a finger enters the object
   deeper than `contact_tol_mm`, that step is undone for the finger and the link's joint and all
   joints proximal to it stop; distal joints keep closing. Joint limits stop joints too.
4. A share `loose_fraction` of grasps is loosened (fingers opened part way) and/or moved off the
   surface (no contact); then Gaussian pose noise, clamped to the joint limits; fingers the noise
   pushed into the object are opened until clear (a few steps).
Penetration of the result: `penetration_depth`.
"""
from typing import NamedTuple

import numpy as np

from sgf_jax.hands.base import lbs
from sgf_jax.hands.procedural import FINGERS, JOINT_LIMITS, clamp_local, local_to_pose

_DEG = np.pi / 180.0
# flexion rate per closing step (rad) of each finger's 3 joints; the thumb closes slower
_RATES = {"thumb": (0.07, 0.10, 0.12), "other": (0.12, 0.15, 0.11)}


class Grasp(NamedTuple):
    """A hand pose relative to the object (object frame, mm).

    local: (16, 3) anatomical joint angles (row 0, the root, is unused: rotation is `rot`).
    shape: (3,) hand betas. rot: (3, 3) hand root rotation; trans: (3,) wrist position.
    contact: False for grasps moved off the surface.
    """
    local: np.ndarray
    shape: np.ndarray
    rot: np.ndarray
    trans: np.ndarray
    contact: bool


def hand_verts_in_object(hand, grasp_local, shape, rot, trans):
    """Hand vertices (V, 3) in the object frame for anatomical angles + root rot + wrist trans."""
    return _rotated_hand(hand, grasp_local, shape, rot) + trans


def _rotated_hand(hand, grasp_local, shape, rot):
    """hand_verts_in_object before the translation (placements that only move the hand share
    it)."""
    pose = np.asarray(local_to_pose(np.asarray(grasp_local, np.float64)))
    pose[:3] = 0.0
    verts, _ = hand(pose, np.asarray(shape, np.float64), np.zeros(3))
    return verts @ rot.T


def penetration_depth(verts_obj, obj):
    """-> (max depth, mean depth over penetrating vertices, count) in mm, hand verts in obj frame."""
    depth = np.maximum(-obj.sdf(verts_obj), 0.0)
    inside = depth > 0
    mean = float(depth[inside].mean()) if inside.any() else 0.0
    return float(depth.max()), mean, int(inside.sum())


def _surface_point(rng, obj):
    """-> (point, outward unit normal) sampled by area on the object mesh."""
    mesh = obj.mesh
    areas = mesh.area_faces
    f = rng.choice(len(areas), p=areas / areas.sum())
    a, b = rng.random(2)
    if a + b > 1.0:
        a, b = 1.0 - a, 1.0 - b
    tri = mesh.vertices[mesh.faces[f]]
    p = tri[0] + a * (tri[1] - tri[0]) + b * (tri[2] - tri[0])
    return p, np.asarray(mesh.face_normals[f], np.float64)


def _palm_target(rng, obj, cam_dir, candidates=3, any_side=False):
    """Of a few area-sampled surface points whose normal does not face away from the camera,
    the one nearest the object's centre line along its normal (palms land on the middle of a
    face rather than hang over an edge). any_side: accept any normal (a last resort).
    -> (point, normal) or (None, None)."""
    best, best_off = (None, None), np.inf
    for _ in range(candidates):
        p, n = _surface_point(rng, obj)
        if n @ cam_dir < -0.2 and not any_side:
            continue
        off = np.linalg.norm(p - (p @ n) * n)  # distance from the centre in the tangent plane
        if off < best_off:
            best, best_off = (p, n), off
    return best


def _hand_rotation(rng, normal, long_axis):
    """Rotation (3, 3) hand -> object: palm (+z) faces -normal, fingers (+y) across long_axis."""
    z = -normal
    if rng.random() < 0.7 and abs(long_axis @ normal) < 0.9:
        y = np.cross(long_axis, normal) * rng.choice([-1.0, 1.0])
        ang = rng.uniform(-25.0, 25.0) * _DEG
        y = np.cos(ang) * y + np.sin(ang) * np.cross(z, y)
    else:
        y = rng.normal(size=3)
    y = y - (y @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def _preshape(rng):
    local = np.zeros((16, 3))
    for spec in FINGERS:
        j = list(spec.joints)
        if spec.name == "thumb":
            local[j] = [[0.15 + 0.15 * rng.random(), 0.0, -0.55 - 0.15 * rng.random()],
                        [0.1, 0.0, 0.0], [0.05, 0.0, 0.0]]
        else:
            local[j, 0] = rng.uniform(0.0, 0.25, 3) * np.array([1.0, 1.0, 0.6])
            local[j[0], 2] = rng.uniform(-0.12, 0.12)
    return clamp_local(local)


def _finger_links(hand):
    """Per finger: (vertex ids of each of its 3 links)."""
    links = []
    for spec in FINGERS:
        links.append([np.where(hand.vertex_bone == j)[0] for j in spec.joints])
    return links


def _link_segments(links, fingers):
    """(vertex ids of the fingers' links, concatenated; the link index of each id)."""
    parts = [v for f in fingers for v in links[f]]
    return np.concatenate(parts), np.repeat(np.arange(len(parts)), [len(v) for v in parts])


def _touching_links(touching, link_of, num_fingers):
    """(num_fingers, 3) bool: does any vertex of each finger's 3 links touch."""
    return np.bincount(link_of[touching], minlength=3 * num_fingers).reshape(-1, 3) > 0


def _close(hand, obj, local, shape, rot, trans, cfg, links):
    """Flex free joints step by step until contact or joint limit (GraspIt-style).

    A finger whose step makes contact first retries with half the step (twice), so contacts are
    found to within a quarter step; then the touching link's joint and its proximal joints stop.
    """
    free = np.ones((len(FINGERS), 3), bool)
    scale = np.ones(len(FINGERS))
    rates = np.array([_RATES["thumb" if s.name == "thumb" else "other"] for s in FINGERS])
    hi = np.array([[JOINT_LIMITS[j, 0, 1] for j in s.joints] for s in FINGERS])
    v_shaped = hand.shaped(np.asarray(shape, np.float64))
    j_rest = np.einsum("jv,vi->ji", hand.joint_regressor.astype(np.float64), v_shaped)
    segments = {}  # active fingers -> (their links' vertex ids, link index of each id)
    for _ in range(cfg.max_close_steps):
        active = free.any(axis=1)
        if not active.any():
            break
        prop = local.copy()
        for f, spec in enumerate(FINGERS):
            j = list(spec.joints)
            prop[j, 0] = np.minimum(prop[j, 0] + rates[f] * scale[f] * free[f], hi[f])
        aa = np.asarray(local_to_pose(prop)).reshape(16, 3)
        aa[0] = 0.0
        verts, _ = lbs(v_shaped, j_rest, aa, hand.weights, hand.parents)
        fingers = tuple(np.flatnonzero(active))
        if fingers not in segments:
            segments[fingers] = _link_segments(links, fingers)
        ids, link_of = segments[fingers]
        touching = obj.sdf(verts[ids] @ rot.T + trans) < -cfg.contact_tol_mm
        for f, hit in zip(fingers, _touching_links(touching, link_of, len(fingers))):
            j = list(FINGERS[f].joints)
            if not hit.any():
                local[j] = prop[j]
                free[f] &= prop[j, 0] < hi[f] - 1e-9
            elif scale[f] > 0.3:
                scale[f] *= 0.5
            else:
                free[f, :int(np.argmax(hit)) + 1] = False  # the touching link and proximal joints
                scale[f] = 1.0
    return local


def _release(hand, obj, local, shape, rot, trans, cfg, links, steps=8, rate=0.03):
    """Open fingers that the pose noise pushed into the object: the joints up to the deepest
    touching link extend by `rate` per step until the finger is clear (or `steps` run out)."""
    ids, link_of = _link_segments(links, range(len(FINGERS)))
    for _ in range(steps):
        sd = obj.sdf(hand_verts_in_object(hand, local, shape, rot, trans))
        clear = True
        hits = _touching_links(sd[ids] < -cfg.contact_tol_mm, link_of, len(FINGERS))
        for spec, hit in zip(FINGERS, hits):
            if hit.any():
                clear = False
                k = 2 - int(np.argmax(hit[::-1]))  # most distal touching link
                local[list(spec.joints[:k + 1]), 0] -= rate
        local = clamp_local(local)
        if clear:
            break
    return local


def sample_grasp(rng, hand, obj, cam_dir, cfg, max_tries=12):
    """One grasp of `obj` (object frame), the camera in direction `cam_dir` (unit, object frame).

    Returns a Grasp; the hand's shape is drawn here too.
    """
    shape = np.clip(rng.normal(0.0, cfg.shape_std, hand.num_betas), -2.5, 2.5)
    long_axis = np.eye(3)[int(np.argmax(obj.extents))]
    palm = hand.vertex_part == 0
    links = _finger_links(hand)
    rest = hand.shaped(shape)
    band = palm & (rest[:, 1] > 40) & (rest[:, 1] < 70)
    palm_point = np.array([5.0, 55.0, rest[band, 2].max()])
    for attempt in range(max_tries):
        # central targets first; if those keep failing (concave objects), any surface point
        p, n = _palm_target(rng, obj, cam_dir, candidates=3 if attempt < max_tries // 2 else 1,
                            any_side=attempt == max_tries - 1)
        if p is None:
            continue
        rot = _hand_rotation(rng, n, long_axis)
        local = _preshape(rng)
        gap = rng.uniform(*cfg.palm_gap_mm)
        trans = p + n * gap - rot @ palm_point
        rotated = _rotated_hand(hand, local, shape, rot)
        for _ in range(6):  # back off until the whole hand is clear
            sd = obj.sdf(rotated + trans)
            if sd.min() >= -cfg.contact_tol_mm:
                break
            trans = trans + n * (cfg.contact_tol_mm - sd.min())
        if sd.min() >= -cfg.contact_tol_mm and sd[palm].min() < 25.0:
            break
    else:  # no clean placement (deeply concave spots): back off further, contact or not
        for _ in range(30):
            sd = obj.sdf(rotated + trans)
            if sd.min() >= -cfg.contact_tol_mm:
                break
            trans = trans + n * (cfg.contact_tol_mm - sd.min() + 1.0)
    local = _close(hand, obj, local, shape, rot, trans, cfg, links)
    contact = True
    if rng.random() < cfg.loose_fraction:
        local[1:, 0] *= rng.uniform(0.2, 0.8)
        if rng.random() < 0.5:
            trans = trans + n * rng.uniform(8.0, 40.0)
            contact = False
    local[1:] += rng.normal(0.0, cfg.pose_noise_deg * _DEG, (15, 3)) * np.array([1.0, 0.3, 0.5])
    local = _release(hand, obj, clamp_local(local), shape, rot, trans, cfg, links)
    local[0] = 0.0
    return Grasp(local, shape, rot, trans, contact)
