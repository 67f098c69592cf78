"""Procedural YCB-like objects: watertight meshes, analytic signed distances, a seen/unseen split.

Every object lives in its own frame (mm): the centre of its axis-aligned bounding box at the
origin; revolved objects have their axis along z. Sizes are in the YCB range and the longest side
is at most 190 mm, so an object and the hand fit the 200 mm cube. Meshes are built
deterministically (no randomness). `sdf(points)` is negative inside; exact for boxes, spheres and
revolved profiles (up to the mesh's 48-gon tessellation, < 0.2 mm), approximate (distance to the
centre curve minus the local radius) for the bent, tapered banana.

Split (like HO-3D's unseen-object test sequences): SEEN objects for training, UNSEEN ones held out.
Ground truth in sphere topology: `sphere_vertices(name, level)`.
"""
import dataclasses
import functools
import itertools
import threading
import warnings

import numpy as np
import trimesh

_SECTIONS = 48  # segments around a revolved object
CORNER_SIGNS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)), np.float32)  # (8, 3)


# ---- primitives: (mesh in the primitive frame, sdf in the primitive frame) ----

def _box(ext):
    half = np.asarray(ext, np.float64) / 2.0

    def sdf(p):
        q = np.abs(p) - half
        return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)

    return trimesh.creation.box(extents=2.0 * half), sdf


def _sphere(radius):
    def sdf(p):
        return np.linalg.norm(p, axis=-1) - radius

    return trimesh.creation.icosphere(subdivisions=3, radius=radius), sdf


def _revolved(profile):
    """profile: (K, 2) (radius, z) from the axis at the bottom round to the axis at the top."""
    prof = np.asarray(profile, np.float64)
    if prof[0, 0] != 0.0 or prof[-1, 0] != 0.0:
        raise ValueError("revolved profile must start and end on the axis (radius 0)")
    # surface segments a -> b of the profile as (S, 1) columns: every point against all at once,
    # (S, N) arrays with the points along the fast axis
    col = lambda x: x[:, None]  # noqa: E731
    a, b = prof[:-1], prof[1:]
    ar, az, abr, abz = col(a[:, 0]), col(a[:, 1]), col(b[:, 0] - a[:, 0]), col(b[:, 1] - a[:, 1])
    den = abr * abr + abz * abz
    # + the axis segment, for the inside test only; horizontal segments never cross a ray
    ca, cb = np.concatenate([a, prof[-1:]]), np.concatenate([b, prof[:1]])
    keep = ca[:, 1] != cb[:, 1]
    car, caz, cbr, cbz = (col(x[keep, i]) for x, i in ((ca, 0), (ca, 1), (cb, 0), (cb, 1)))

    def sdf(p):
        return np.concatenate([_rows(p[i:i + 8192]) for i in range(0, len(p), 8192)]
                              or [np.zeros(0)])

    def _rows(p):
        qr = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)  # (N,)
        qz = p[:, 2]
        t = np.clip(((qr - ar) * abr + (qz - az) * abz) / den, 0, 1)  # (S, N) nearest on each
        dist2 = ((qr - ar - t * abr) ** 2 + (qz - az - t * abz) ** 2).min(axis=0)
        straddle = (caz > qz) != (cbz > qz)  # even-odd ray crossing along +r
        xc = car + (qz - caz) * (cbr - car) / (cbz - caz)
        crossings = (straddle & (qr < xc)).sum(axis=0)
        dist = np.sqrt(dist2)
        return np.where(crossings % 2 == 1, -dist, dist)

    return trimesh.creation.revolve(prof, sections=_SECTIONS), sdf


def _banana(bend_radius, span_deg, r_mid, r_end, rings=28, ring_verts=16):
    """A tapered tube bent along a circular arc in the x-y plane, round (hemispherical) ends."""
    phi = np.deg2rad(span_deg) / 2.0
    R = bend_radius

    def radius(theta):
        return r_end + (r_mid - r_end) * np.cos(0.5 * np.pi * theta / phi)

    def curve(theta):
        return np.stack([R * np.sin(theta), R * np.cos(theta), np.zeros_like(theta)], -1)

    def sdf(p):
        theta = np.clip(np.arctan2(p[:, 0], p[:, 1]), -phi, phi)
        return np.linalg.norm(p - curve(theta), axis=-1) - radius(theta)

    # mesh: rings perpendicular to the curve + a half-sphere of rings at each end
    k = np.arange(ring_verts) * 2.0 * np.pi / ring_verts
    z_axis = np.array([0.0, 0.0, 1.0])
    centres, tangents, radii = [], [], []
    for th in np.linspace(-phi, phi, rings):
        centres.append(curve(np.array(th)))
        tangents.append(np.array([np.cos(th), -np.sin(th), 0.0]))
        radii.append(radius(th))
    ends = [(centres[0], tangents[0], radii[0], -1.0), (centres[-1], tangents[-1], radii[-1], 1.0)]
    for a in np.deg2rad([30.0, 55.0, 75.0]):  # rings of the end caps, outward
        for (c0, t0, r0, sign), at_start in zip(ends, (True, False)):
            ring = (c0 + sign * t0 * r0 * np.sin(a), t0, r0 * np.cos(a))
            for lst, val in zip((centres, tangents, radii), ring):
                if at_start:
                    lst.insert(0, val)
                else:
                    lst.append(val)
    verts = []
    for c, t, r in zip(centres, tangents, radii):
        n1 = np.cross(z_axis, t)
        verts.append(c + r * (np.cos(k)[:, None] * n1 + np.sin(k)[:, None] * z_axis))
    num_rings = len(verts)
    verts = np.concatenate(verts)
    n_ring = len(verts)
    tip0 = ends[0][0] - ends[0][1] * ends[0][2]  # apexes: end centre -/+ tangent * radius
    tip1 = ends[1][0] + ends[1][1] * ends[1][2]
    verts = np.concatenate([verts, tip0[None], tip1[None]])
    i = np.arange(num_rings - 1)[:, None]
    j = np.arange(ring_verts)[None]
    a = i * ring_verts + j
    b = i * ring_verts + (j + 1) % ring_verts
    faces = np.concatenate([np.stack([a, b, b + ring_verts], -1).reshape(-1, 3),
                            np.stack([a, b + ring_verts, a + ring_verts], -1).reshape(-1, 3)])
    jj = np.arange(ring_verts)
    faces = np.concatenate([
        faces,
        np.stack([np.full(ring_verts, n_ring), (jj + 1) % ring_verts, jj], -1),
        np.stack([np.full(ring_verts, n_ring + 1), n_ring - ring_verts + jj,
                  n_ring - ring_verts + (jj + 1) % ring_verts], -1),
    ])
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh, sdf


def _can(radius, height, bevel=3.0):
    h = height / 2.0
    return _revolved([[0, -h], [radius - bevel, -h], [radius, -h + bevel], [radius, h - bevel],
                      [radius - bevel, h], [0, h]])


def _cup(radius, height, wall, bottom, rim=1.5, taper=0.0):
    """Open cup (mug body, bowl): outer wall, rounded rim, inner wall, inner floor."""
    h = height / 2.0
    r_bot = radius - taper
    return _revolved([[0, -h], [r_bot - 4.0, -h], [r_bot, -h + 4.0], [radius, h - rim],
                      [radius - wall / 2.0, h], [radius - wall, h - rim],
                      [r_bot - wall, -h + bottom + 3.0], [r_bot - wall - 3.0, -h + bottom],
                      [0, -h + bottom]])


def _bottle(body_r, height, shoulder_z, neck_r, neck_z, cap_r):
    """Body, shoulder, neck and a screw cap; z from -height/2."""
    h = height / 2.0
    return _revolved([[0, -h], [body_r - 4.0, -h], [body_r, -h + 4.0], [body_r, -h + shoulder_z],
                      [neck_r, -h + neck_z], [neck_r, -h + neck_z + 4.0], [cap_r, -h + neck_z + 4.0],
                      [cap_r, h - 1.5], [cap_r - 1.5, h], [0, h]])


def _marker(radius, length, tip_len):
    h = length / 2.0
    return _revolved([[0, -h], [radius - 1.0, -h], [radius, -h + 1.0], [radius, h - tip_len],
                      [radius * 0.55, h - tip_len * 0.35], [radius * 0.3, h], [0, h]])


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """name, the YCB class it imitates, and its builder (a callable -> (mesh, sdf))."""
    name: str
    ycb_like: str
    build: object


# Order fixes the object ids (obj_id = index here).
OBJECT_SPECS = (
    ObjectSpec("sugar_box", "004_sugar_box", lambda: _box((38, 89, 175))),
    ObjectSpec("pudding_box", "008_pudding_box", lambda: _box((35, 110, 89))),
    ObjectSpec("master_chef_can", "002_master_chef_can", lambda: _can(51, 139)),
    ObjectSpec("mustard_bottle", "006_mustard_bottle",
               lambda: _bottle(33, 185, 135, 12, 160, 14)),
    ObjectSpec("mug", "025_mug (body, no handle)", lambda: _cup(40, 82, 6, 7)),
    ObjectSpec("banana", "011_banana", lambda: _banana(110, 90, 18, 8)),
    ObjectSpec("softball", "054_softball", lambda: _sphere(48)),
    ObjectSpec("wood_block", "036_wood_block (scaled to 150)", lambda: _box((70, 70, 150))),
    ObjectSpec("large_marker", "040_large_marker", lambda: _marker(9, 121, 14)),
    ObjectSpec("potted_meat_can", "010_potted_meat_can", lambda: _box((50, 97, 82))),
    ObjectSpec("tomato_soup_can", "005_tomato_soup_can", lambda: _can(33.5, 101, 2.5)),
    ObjectSpec("gelatin_box", "009_gelatin_box", lambda: _box((28, 85, 73))),
    ObjectSpec("bleach_bottle", "021_bleach_cleanser (round, 190)",
               lambda: _bottle(36, 190, 120, 15, 150, 16)),
    ObjectSpec("bowl", "024_bowl", lambda: _cup(80, 55, 5, 6, taper=25.0)),
    ObjectSpec("orange", "049_small_ball / fruit", lambda: _sphere(37)),
)
OBJECT_NAMES = tuple(s.name for s in OBJECT_SPECS)
UNSEEN_OBJECTS = ("tomato_soup_can", "gelatin_box", "bleach_bottle", "bowl", "orange")
SEEN_OBJECTS = tuple(n for n in OBJECT_NAMES if n not in UNSEEN_OBJECTS)


def object_id(name):
    """Object name -> its integer id (index into OBJECT_NAMES)."""
    if name not in OBJECT_NAMES:
        raise ValueError(f"unknown object {name!r}; known: {OBJECT_NAMES}")
    return OBJECT_NAMES.index(name)


def split_object_ids(which):
    """'seen' | 'unseen' | 'all' -> (n,) int32 object ids."""
    names = {"seen": SEEN_OBJECTS, "unseen": UNSEEN_OBJECTS, "all": OBJECT_NAMES}
    if which not in names:
        raise ValueError(f"object split {which!r}: expected one of {sorted(names)}")
    return np.array([object_id(n) for n in names[which]], np.int32)


@dataclasses.dataclass(frozen=True, eq=False)
class SynthObject:
    """One library object in its own frame (mm, bounding-box centre at the origin).

    mesh: watertight trimesh. corners: (8, 3) box corners, order CORNER_SIGNS * extents / 2.
    """
    name: str
    ycb_like: str
    object_id: int
    mesh: trimesh.Trimesh
    extents: np.ndarray
    corners: np.ndarray
    _sdf: object
    _offset: np.ndarray

    def sdf(self, points):
        """(N, 3) object-frame points (mm) -> (N,) signed distance, negative inside."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        return self._sdf(p + self._offset)


@functools.lru_cache(maxsize=None)
def get_object(name):
    """Name or id -> SynthObject (built once per process)."""
    if isinstance(name, (int, np.integer)):
        if not 0 <= int(name) < len(OBJECT_SPECS):
            raise ValueError(f"object id {name} out of range [0, {len(OBJECT_SPECS)})")
        name = OBJECT_NAMES[int(name)]
    spec = OBJECT_SPECS[object_id(name)]
    mesh, sdf = spec.build()
    offset = mesh.bounds.mean(0)  # primitive frame -> object frame: subtract the bbox centre
    mesh = trimesh.Trimesh(np.asarray(mesh.vertices) - offset, mesh.faces, process=False)
    if not mesh.is_watertight:
        raise RuntimeError(f"object {name}: mesh is not watertight (library bug)")
    ext = (mesh.bounds[1] - mesh.bounds[0]).astype(np.float32)
    corners = (CORNER_SIGNS * ext / 2.0).astype(np.float32)
    return SynthObject(name, spec.ycb_like, object_id(name), mesh, ext, corners, sdf,
                       offset.astype(np.float64))


def object_table():
    """-> list of dicts (id, name, ycb_like, split, extents mm, faces) for docs and reports."""
    rows = []
    for i, name in enumerate(OBJECT_NAMES):
        obj = get_object(name)
        rows.append(dict(id=i, name=name, ycb_like=obj.ycb_like,
                         split="unseen" if name in UNSEEN_OBJECTS else "seen",
                         extents_mm=tuple(float(round(e, 1)) for e in obj.extents),
                         faces=len(obj.mesh.faces)))
    return rows


# ---- ground truth in sphere topology ----

def sdf_gradient(obj, points, eps=0.25):
    """(N, 3) -> (N, 3) unit gradient of obj.sdf by central differences (outward normal)."""
    p = np.asarray(points, np.float64)
    g = np.stack([obj.sdf(p + eps * e) - obj.sdf(p - eps * e) for e in np.eye(3)], -1)
    return g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)


def project_to_surface(obj, points, steps=60):
    """(N, 3) object-frame points -> (N, 3) their nearest surface points (Newton steps on sdf)."""
    p = np.asarray(points, np.float64).copy()
    for _ in range(steps):
        p -= obj.sdf(p)[:, None] * sdf_gradient(obj, p)
    return p

def _project_sphere(obj, level):
    """INTERIM mapping (used only when the registration is unavailable or not asked for): cast a
    ray from the object's centre along each unit-sphere vertex direction and keep the farthest
    surface hit; a ray that hits nothing (concave or off-centre shapes) takes the surface point
    closest to the sphere vertex scaled to the bounding radius (`project_to_surface`). Not the
    paper's deformation: the vertices do not spread evenly over concave parts (mug and bowl
    cavities, the banana's inside)."""
    from sgf_jax.geometry.icosphere import icosphere
    dirs, _ = icosphere(level)
    dirs = dirs.astype(np.float64)
    radius = float(np.linalg.norm(obj.mesh.vertices, axis=1).max()) * 1.05
    origins = np.zeros_like(dirs)
    locs, ray_ids, _ = obj.mesh.ray.intersects_location(origins, dirs, multiple_hits=True)
    out = np.full_like(dirs, np.nan)
    dist = np.einsum("ij,ij->i", locs, dirs[ray_ids])
    order = np.argsort(dist)  # later (farther) hits overwrite nearer ones
    out[ray_ids[order]] = locs[order]
    miss = np.isnan(out[:, 0])
    if miss.any():
        off_axis = np.array([0.37, 0.21, 0.0])  # symmetric shapes: keep off the axis
        out[miss] = project_to_surface(obj, dirs[miss] * radius + off_axis)
    return out.astype(np.float32)


def cache_dir():
    """Where registered sphere shapes are cached: sgf_jax.objects.approximation's cache
    ($SGF_JAX_CACHE/objects, default ~/.cache/sgf_jax/objects)."""
    from sgf_jax.objects import approximation
    return approximation.cache_root() / "objects"


def _registered(names, level, iters, progress=False):
    """Deformed icospheres from sgf_jax.objects.approximation (SPEC 5), or None if unavailable.

    Uses its on-disk cache (keyed by mesh and settings), so only the first process that needs an
    object pays for the registration; objects not yet cached register together in one batch.
    """
    try:
        from sgf_jax.objects import approximation
    except ImportError:
        return None
    meshes = {n: (np.asarray(get_object(n).mesh.vertices), np.asarray(get_object(n).mesh.faces))
              for n in names}
    cached = getattr(approximation, "approximate_cached_many", None)
    if cached is None:
        warnings.warn("sgf_jax.objects.approximation has no approximate_cached_many: registering "
                      "in this process without an on-disk cache")
        result = approximation.register(list(meshes.values()), level=level, iters=iters,
                                        names=list(meshes), progress=progress)
        return [np.asarray(r.verts, np.float32) for r in result]
    result = cached(meshes, level=level, iters=iters, progress=progress)
    return [np.asarray(result[n].verts, np.float32) for n in names]


_SPHERE_CACHE = {}
_SPHERE_LOCK = threading.Lock()


def sphere_vertices(names, level=4, iters=2000, method="register"):
    """Ground-truth object shapes in sphere topology, object frame (mm).

    Args:
      names: object names or ids.
      level: icosphere level (4 = 2562 vertices as the paper; tests use 2 or 3).
      iters: registration iterations (2000 as the paper; tests use few).
      method: 'register' = the icosphere deformation of sgf_jax.objects.approximation (falls back
        to 'project' with a warning if that module is missing); 'project' = the interim mapping.
    Returns:
      list of (V, 3) float32 arrays, one per name; cached per process.
    """
    if method not in ("register", "project"):
        raise ValueError(f"sphere method {method!r}: expected 'register' or 'project'")
    names = [OBJECT_NAMES[int(n)] if isinstance(n, (int, np.integer)) else n for n in names]
    with _SPHERE_LOCK:  # the loader's threads ask at once: the first computes, the rest wait
        todo = [n for n in names if (n, level, iters, method) not in _SPHERE_CACHE]
        if todo:
            verts = _registered(todo, level, iters) if method == "register" else None
            if verts is None:
                if method == "register":
                    warnings.warn("sgf_jax.objects.approximation unavailable: using the INTERIM "
                                  "ray-projection sphere mapping for object ground truth")
                verts = [_project_sphere(get_object(n), level) for n in todo]
            for n, v in zip(todo, verts):
                _SPHERE_CACHE[(n, level, iters, method)] = v
    return [_SPHERE_CACHE[(n, level, iters, method)] for n in names]


def main(argv=None):
    """`python -m sgf_jax.objects.library [--level 4] [--iters 2000] [--split all]`: print the
    object table and register (or load from the cache) every object's sphere shape, so that
    training processes find them cached."""
    import argparse
    ap = argparse.ArgumentParser(description=main.__doc__.splitlines()[0])
    ap.add_argument("--level", type=int, default=4)
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--split", default="all", choices=["seen", "unseen", "all"])
    args = ap.parse_args(argv)
    names = [OBJECT_NAMES[i] for i in split_object_ids(args.split)]
    print(f"{'id':>3} {'name':18s} {'split':7s} {'extents mm':>22s}  surface dist mm (mean / max)")
    verts = _registered(names, args.level, args.iters, progress=True)
    if verts is None:
        raise SystemExit("sgf_jax.objects.approximation is not available")
    for n, v in zip(names, verts):
        obj = get_object(n)
        d = np.abs(obj.sdf(v))
        ext = " x ".join(f"{e:.0f}" for e in obj.extents)
        split = "unseen" if n in UNSEEN_OBJECTS else "seen"
        print(f"{obj.object_id:3d} {n:18s} {split:7s} {ext:>22s}  {d.mean():6.2f} / {d.max():6.2f}")
    print(f"cached in {cache_dir()}")


if __name__ == "__main__":
    main()
