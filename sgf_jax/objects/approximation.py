"""Object approximation (SPEC 5): deform one unit icosphere to every object mesh, in JAX, batched.

Each target S is scaled and translated into the unit ball (translation = centre of its bounding
box, scale = largest vertex distance from it), then per-vertex displacements D of the icosphere are
found by SGD (lr 1.0, momentum 0.9) on

    w_C Chamfer + w_L Laplacian + w_N normal consistency + w_E edge length   (1, 0.1, 0.01, 1),

with the terms as PyTorch3D defines them (its deform-source-mesh-to-target tutorial, which the
paper's reference script follows):
  Chamfer: mean over source samples of the squared distance to the nearest target sample, plus the
    same from target to source; 5,000 samples of each surface, drawn afresh every iteration (faces
    by area, uniform barycentrics), differentiable w.r.t. the deformed vertices.
  Laplacian: uniform Laplacian, mean over vertices of |mean(neighbours) - v|.
  Normal consistency: mean over pairs of faces sharing an edge of 1 - cos(n_a, n_b).
  Edge length: mean over edges of |v_i - v_j|^2 (target length 0).
Result: S ~ scale * (sphere + D) + translation, all objects in the icosphere's topology.

A batch of objects registers in one jit'd program: `vmap` over objects whose target meshes are
padded to common sizes with zero-area faces (never sampled).
"""
import concurrent.futures
import dataclasses
import functools
import logging
import os
import tempfile
import time
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy.spatial import cKDTree

from sgf_jax.geometry.graph import unique_edges
from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.io.files import cache_lock

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class RegisterSettings:
    """Optimisation settings; the defaults are the paper's reference (SPEC 5)."""
    level: int = 4
    iters: int = 2000
    num_samples: int = 5000
    lr: float = 1.0
    momentum: float = 0.9
    w_chamfer: float = 1.0
    w_laplacian: float = 0.1
    w_normal: float = 0.01
    w_edge: float = 1.0
    eval_samples: int = 10000
    nn: str = "auto"  # nearest neighbours: 'kdtree' (host, exact), 'dense' (on device), 'auto'
    seed: int = 0


class Approximation(NamedTuple):
    """One registered object, in the units of its input mesh (mm by convention).

    verts: (V, 3) float32 deformed icosphere, object frame = scale * (sphere + D) + translation.
    scale: float; translation: (3,) float32.
    chamfer_mm: symmetric Chamfer distance, mean of the two mean point-to-surface distances over
      `eval_samples` samples of each surface (not squared).
    p95_mm: 95th percentile of those point-to-surface distances, both directions pooled.
    """
    verts: np.ndarray
    scale: float
    translation: np.ndarray
    chamfer_mm: float
    p95_mm: float


# ---------------------------------------------------------------------------------------------
# Input checks and normalisation


def validate_mesh(name: str, verts, faces):
    """-> (verts (V, 3) float64, faces (F, 3) int32), or a ValueError naming the mesh."""
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[-1] != 3 or len(verts) == 0:
        raise ValueError(f"mesh {name!r}: expected vertices (V, 3) with V > 0, got {verts.shape}")
    if faces.size == 0:
        raise ValueError(f"mesh {name!r}: has no faces")
    if faces.ndim != 2 or faces.shape[-1] != 3:
        raise ValueError(f"mesh {name!r}: expected triangle faces (F, 3), got {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ValueError(f"mesh {name!r}: face indices must lie in [0, {len(verts)}), got "
                         f"[{faces.min()}, {faces.max()}]")
    if not np.all(np.isfinite(verts)):
        raise ValueError(f"mesh {name!r}: vertices contain NaN or inf")
    area = face_areas(verts, faces)
    extent = np.ptp(verts, axis=0).max()
    if extent <= 0 or area.sum() <= 1e-12 * extent ** 2:
        raise ValueError(f"mesh {name!r}: degenerate, total surface area {area.sum():.3g} "
                         f"(bounding box extent {extent:.3g})")
    return verts, faces.astype(np.int32)


def face_areas(verts, faces):
    """(F,) triangle areas; numpy or jnp."""
    xp = jnp if isinstance(verts, jax.Array) else np
    t = verts[faces]  # (F, 3, 3)
    n = xp.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    return 0.5 * xp.sqrt(xp.sum(n * n, axis=-1))


def unit_ball_transform(verts):
    """-> (scale, translation (3,)) with (verts - translation) / scale inside the unit ball."""
    lo, hi = verts.min(0), verts.max(0)
    translation = 0.5 * (lo + hi)
    scale = float(np.linalg.norm(verts - translation, axis=-1).max())
    return scale, translation


# ---------------------------------------------------------------------------------------------
# The template (icosphere) and its static index structures


class Template(NamedTuple):
    """Icosphere and the static index arrays the regularisers need.

    verts (V, 3) float32 unit sphere; faces (F, 3) int32; edges (E, 2) int32 unique, i < j;
    nbrs (V, M) int32 neighbour indices padded with the vertex itself, nbr_w (V, M) float32
    1 / degree for real neighbours and 0 for padding; face_pairs (P, 2) int32 the faces on either
    side of every edge (all pairs where an edge has more than two faces).
    """
    verts: np.ndarray
    faces: np.ndarray
    edges: np.ndarray
    nbrs: np.ndarray
    nbr_w: np.ndarray
    face_pairs: np.ndarray


def make_template(verts, faces) -> Template:
    """Static index arrays of any triangle mesh (the icosphere in practice)."""
    verts, faces = np.asarray(verts, np.float32), np.asarray(faces, np.int32)
    edges = unique_edges(faces)
    n = len(verts)
    both = np.concatenate([edges, edges[:, ::-1]])  # (2E, 2) directed (v, neighbour)
    both = both[np.argsort(both[:, 0], kind="stable")]
    deg = np.bincount(both[:, 0], minlength=n)
    m = max(int(deg.max()), 1)
    start = np.concatenate([[0], np.cumsum(deg)[:-1]])
    slot = np.arange(len(both)) - start[both[:, 0]]
    nbrs = np.tile(np.arange(n, dtype=np.int32)[:, None], (1, m))
    nbr_w = np.zeros((n, m), np.float32)
    nbrs[both[:, 0], slot] = both[:, 1]
    nbr_w[both[:, 0], slot] = 1.0 / deg[both[:, 0]]
    return Template(verts, faces, edges, nbrs, nbr_w, _face_pairs(faces))


def _face_pairs(faces) -> np.ndarray:
    """(P, 2) pairs of faces sharing an edge."""
    half = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(faces)), 3)
    keep = half[:, 0] != half[:, 1]
    half, owner = half[keep], owner[keep]
    _, group, counts = np.unique(half, axis=0, return_inverse=True, return_counts=True)
    order = np.argsort(group, kind="stable")
    group, owner = group.reshape(-1)[order], owner[order]
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pairs = [np.stack([owner[start[counts == 2]], owner[start[counts == 2] + 1]], -1)]
    for g in np.nonzero(counts > 2)[0]:  # non-manifold edges: every pair
        fs = owner[start[g]:start[g] + counts[g]]
        pairs.append(np.array([(a, b) for i, a in enumerate(fs) for b in fs[i + 1:]]))
    return np.concatenate(pairs).astype(np.int32).reshape(-1, 2)


# ---------------------------------------------------------------------------------------------
# Loss terms (jnp, one mesh; vmap for batches)


def laplacian_loss(verts, nbrs, nbr_w):
    """Uniform Laplacian smoothness: mean_i |sum_j w_ij v_j - v_i| (w = 1/deg over neighbours)."""
    verts = jnp.asarray(verts)
    lap = jnp.einsum("vm,vmc->vc", nbr_w, verts[jnp.asarray(nbrs)]) - verts  # (V, 3)
    return jnp.mean(_safe_norm(lap))


def normal_consistency_loss(verts, faces, face_pairs):
    """Mean over face pairs sharing an edge of 1 - cos(n_a, n_b)."""
    t = jnp.asarray(verts)[jnp.asarray(faces)]  # (F, 3, 3)
    n = jnp.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])  # (F, 3) unnormalised normals
    pairs = jnp.asarray(face_pairs)
    a, b = n[pairs[:, 0]], n[pairs[:, 1]]
    cos = jnp.sum(a * b, -1) / jnp.maximum(_safe_norm(a) * _safe_norm(b), 1e-6)
    return jnp.mean(1.0 - cos)


def edge_loss(verts, edges):
    """Mean squared edge length."""
    verts, edges = jnp.asarray(verts), jnp.asarray(edges)
    d = verts[edges[:, 0]] - verts[edges[:, 1]]
    return jnp.mean(jnp.sum(d * d, -1))


def _safe_norm(x):
    """|x| along the last axis with a zero (not NaN) gradient at 0."""
    s = jnp.sum(x * x, -1)
    pos = s > 1e-20
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, s, 1.0)), 0.0)


def sample_surface(key, verts, faces, n: int, areas=None):
    """n points (n, 3) uniform on the surface: faces by area, uniform barycentrics.

    Differentiable w.r.t. `verts` (the face choice and barycentrics are not). Zero-area faces
    (padding) are never chosen.
    """
    faces = jnp.asarray(faces)
    if areas is None:
        areas = face_areas(jax.lax.stop_gradient(verts), faces)
    cdf = jnp.cumsum(areas)
    k1, k2 = jax.random.split(key)
    u = jax.random.uniform(k1, (n,)) * cdf[-1]
    f = jnp.clip(jnp.searchsorted(cdf, u, side="right"), 0, faces.shape[0] - 1)  # (n,)
    r = jax.random.uniform(k2, (n, 2))
    s = jnp.sqrt(r[:, :1])
    w = jnp.concatenate([1.0 - s, s * (1.0 - r[:, 1:]), s * r[:, 1:]], -1)  # (n, 3)
    return jnp.einsum("nk,nkc->nc", w, verts[faces[f]])


def nearest_indices(x, y, method: str = "dense"):
    """Exact nearest neighbours: (x (N,3), y (M,3)) -> (index in y of each x (N,), of x for each y (M,)).

    'dense' computes the (N, M) distance matrix on the device; 'kdtree' asks scipy's cKDTree on the
    host (much faster on CPU, same answer up to ties). Not differentiable (stop_gradient).
    """
    x, y = jax.lax.stop_gradient(x), jax.lax.stop_gradient(y)
    if method == "dense":
        d = jnp.sum(x * x, 1)[:, None] - 2.0 * x @ y.T + jnp.sum(y * y, 1)[None]  # (N, M)
        return jnp.argmin(d, 1).astype(jnp.int32), jnp.argmin(d, 0).astype(jnp.int32)
    if method != "kdtree":
        raise ValueError(f"nn: expected 'dense' or 'kdtree', got {method!r}")
    shapes = (jax.ShapeDtypeStruct(x.shape[:-1], jnp.int32),
              jax.ShapeDtypeStruct(y.shape[:-1], jnp.int32))
    return jax.pure_callback(_kdtree_nn, shapes, x, y, vmap_method="broadcast_all")


# Threads of the host-side nearest-neighbour searches (one tree build + query per object and
# direction; scipy releases the GIL in both): $SGF_JAX_KDTREE_THREADS, else every CPU. While they
# run, the registration program waits on its callback, so they have the cores to themselves.
KDTREE_THREADS = int(os.environ.get("SGF_JAX_KDTREE_THREADS", 0)) or (os.cpu_count() or 1)
_KDTREE_POOL: dict[int, concurrent.futures.ThreadPoolExecutor] = {}
if hasattr(os, "register_at_fork"):  # a forked child has none of the parent's pool threads
    os.register_at_fork(after_in_child=_KDTREE_POOL.clear)


def _nearest(points, tree_points):
    """Index in tree_points of each of points' nearest neighbours (exact)."""
    fast = dict(balanced_tree=False, compact_nodes=False)  # quicker to build, same answers
    return cKDTree(tree_points, **fast).query(points)[1]


def _kdtree_nn(x, y):
    """Host side of `nearest_indices`; x (..., N, 3), y (..., M, 3) with equal leading dims."""
    x, y = np.asarray(x), np.asarray(y)  # never run jax ops inside a callback (deadlock)
    lead = x.shape[:-2]
    xs, ys = x.reshape(-1, *x.shape[-2:]), y.reshape(-1, *y.shape[-2:])
    jobs = [(a, b) for a, b in zip(xs, ys)] + [(b, a) for a, b in zip(xs, ys)]
    workers = min(KDTREE_THREADS, len(jobs))
    if workers > 1:
        pool = _KDTREE_POOL.get(workers)
        if pool is None:
            pool = _KDTREE_POOL[workers] = concurrent.futures.ThreadPoolExecutor(
                workers, thread_name_prefix="sgf-kdtree")
        found = list(pool.map(lambda job: _nearest(*job), jobs))
    else:
        found = [_nearest(*job) for job in jobs]
    n = len(xs)
    return (np.stack(found[:n]).astype(np.int32).reshape(*lead, x.shape[-2]),
            np.stack(found[n:]).astype(np.int32).reshape(*lead, y.shape[-2]))


def chamfer_loss(x, y, method: str = "dense"):
    """PyTorch3D's chamfer_distance: mean_x min_y |x-y|^2 + mean_y min_x |x-y|^2 (differentiable)."""
    ixy, iyx = nearest_indices(x, y, method)
    return (jnp.mean(jnp.sum((x - y[ixy]) ** 2, -1)) + jnp.mean(jnp.sum((y - x[iyx]) ** 2, -1)))


# ---------------------------------------------------------------------------------------------
# The optimisation (one jit'd, vmapped program for a batch)


class Target(NamedTuple):
    verts: jax.Array  # (Vt, 3) normalised, zero-padded
    faces: jax.Array  # (Ft, 3) padded with [0, 0, 0] (zero area)
    areas: jax.Array  # (Ft,) 0 for padding


def _loss_terms(disp, key, tmpl: Template, target: Target, s: RegisterSettings, nn: str):
    v = jnp.asarray(tmpl.verts) + disp
    k_src, k_tgt = jax.random.split(key)
    src = sample_surface(k_src, v, tmpl.faces, s.num_samples)
    tgt = sample_surface(k_tgt, target.verts, target.faces, s.num_samples, areas=target.areas)
    terms = {"chamfer": chamfer_loss(src, tgt, nn),
             "laplacian": laplacian_loss(v, tmpl.nbrs, tmpl.nbr_w),
             "normal": normal_consistency_loss(v, tmpl.faces, tmpl.face_pairs),
             "edge": edge_loss(v, tmpl.edges)}
    total = (s.w_chamfer * terms["chamfer"] + s.w_laplacian * terms["laplacian"]
             + s.w_normal * terms["normal"] + s.w_edge * terms["edge"])
    return total, terms


def make_runner(tmpl: Template, s: RegisterSettings, nn: str):
    """jit'd (disp (B,V,3), opt_state, keys (B,T), active (B,T) bool, target) -> (disp, opt_state,
    terms {name: (B,T)}); inactive steps leave the state unchanged."""
    tmpl = Template(*[jnp.asarray(a) for a in tmpl])
    opt = optax.sgd(s.lr, momentum=s.momentum)
    grad_fn = jax.grad(_loss_terms, has_aux=True)

    def run_one(disp, opt_state, keys, active, target):
        def step(carry, xs):
            key, on = xs
            d, o = carry
            g, terms = grad_fn(d, key, tmpl, target, s, nn)
            upd, o_new = opt.update(g, o, d)
            new = (optax.apply_updates(d, upd), o_new)
            # steps past the requested count (the last chunk's padding) change nothing
            return jax.tree.map(lambda a, b: jnp.where(on, a, b), new, (d, o)), terms

        (disp, opt_state), terms = jax.lax.scan(step, (disp, opt_state), (keys, active))
        return disp, opt_state, terms

    return opt, jax.jit(jax.vmap(run_one))


@functools.lru_cache(maxsize=8)
def _cached_runner(s: RegisterSettings, nn: str):
    """(template, optimiser, jit'd runner) per optimisation setting, so repeated calls in one
    process reuse the compiled program."""
    tmpl = make_template(*icosphere(s.level))
    return (tmpl, *make_runner(tmpl, s, nn))


def pad_targets(normed: Sequence[tuple], bucket: int = 256) -> Target:
    """Stack normalised (verts, faces) to common sizes (rounded up to `bucket`)."""
    nv = -(-max(len(v) for v, _ in normed) // bucket) * bucket
    nf = -(-max(len(f) for _, f in normed) // bucket) * bucket
    verts = np.zeros((len(normed), nv, 3), np.float32)
    faces = np.zeros((len(normed), nf, 3), np.int32)
    areas = np.zeros((len(normed), nf), np.float32)
    for i, (v, f) in enumerate(normed):
        verts[i, :len(v)], faces[i, :len(f)] = v, f
        areas[i, :len(f)] = face_areas(v, f)
    return Target(jnp.asarray(verts), jnp.asarray(faces), jnp.asarray(areas))


def resolve_nn(method: str) -> str:
    if method == "auto":
        return "kdtree" if jax.default_backend() == "cpu" else "dense"
    if method not in ("dense", "kdtree"):
        raise ValueError(f"nn: expected 'auto', 'dense' or 'kdtree', got {method!r}")
    return method


def register(meshes, level: int = 4, iters: int = 2000, seed: int = 0, names=None,
             settings: RegisterSettings | None = None, progress: bool = False,
             chunk: int = 50) -> list[Approximation]:
    """Deform the level-`level` icosphere to each (verts (V,3), faces (F,3)) mesh, all in one batch.

    Units are those of the input (mm by convention). `settings` overrides the defaults; `level`,
    `iters` and `seed` override the settings. Returns one `Approximation` per mesh, in order.
    """
    s = dataclasses.replace(settings or RegisterSettings(), level=level, iters=iters, seed=seed)
    names = list(names) if names is not None else [f"mesh_{i}" for i in range(len(meshes))]
    if len(meshes) == 0:
        raise ValueError("register: no meshes given")
    checked = [validate_mesh(n, v, f) for n, (v, f) in zip(names, meshes)]
    frames = [unit_ball_transform(v) for v, _ in checked]
    normed = [((v - t) / sc, f) for (v, f), (sc, t) in zip(checked, frames)]
    disp = fit_displacements(normed, s, progress=progress, chunk=chunk)
    tmpl_v, tmpl_f = icosphere(s.level)
    out = []
    for i, ((v, f), (sc, t)) in enumerate(zip(checked, frames)):
        approx = (sc * (tmpl_v.astype(np.float64) + disp[i]) + t).astype(np.float32)
        cham, p95 = fit_quality(approx, tmpl_f, v, f, s.eval_samples, seed=s.seed + i)
        out.append(Approximation(approx, float(sc), np.asarray(t, np.float32), cham, p95))
    return out


def fit_displacements(normed, s: RegisterSettings, progress: bool = False, chunk: int = 50):
    """Normalised targets [(verts, faces)] -> displacements (B, V, 3) float32 of the unit icosphere."""
    tmpl, opt, run = _cached_runner(dataclasses.replace(s, iters=0, seed=0, eval_samples=0),
                                    resolve_nn(s.nn))
    target = pad_targets(normed)
    b = len(normed)
    disp = jnp.zeros((b, len(tmpl.verts), 3), jnp.float32)
    opt_state = jax.vmap(opt.init)(disp)
    base = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(s.seed), i))(jnp.arange(b))
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=s.iters, desc=f"register {b} object(s), level {s.level}", unit="it")
    chunk = max(1, min(chunk, s.iters))
    done = 0
    while done < s.iters:
        n = min(chunk, s.iters - done)
        keys = jax.vmap(lambda k: jax.random.split(jax.random.fold_in(k, done), chunk))(base)
        active = jnp.broadcast_to(jnp.arange(chunk) < n, (b, chunk))
        disp, opt_state, terms = run(disp, opt_state, keys, active, target)
        done += n
        if bar is not None:
            bar.update(n)
            bar.set_postfix(chamfer=f"{float(jnp.mean(terms['chamfer'][:, n - 1])):.2e}")
        else:
            disp.block_until_ready()
    if bar is not None:
        bar.close()
    disp = np.asarray(disp)
    if not np.all(np.isfinite(disp)):
        raise FloatingPointError("register: the optimisation diverged (non-finite displacements)")
    return disp


# ---------------------------------------------------------------------------------------------
# Fit quality (exact point-to-surface distances)


def _point_triangle_d2(q, a, b, c, xp):
    """Squared distance from points q to triangles (a, b, c), all broadcastable (..., 3) -> (...).

    The plane distance where the projection falls inside the triangle, else the nearest of the
    three edge segments; zero-area triangles count only through their edges.
    """
    n = xp.cross(b - a, c - a)
    nn = xp.sum(n * n, -1)
    h = xp.sum((q - a) * n, -1)  # scaled signed plane distance
    ok = nn > 1e-30
    safe_nn = xp.where(ok, nn, 1.0)
    proj = q - (h / safe_nn)[..., None] * n
    inside = ok
    for u, v in ((a, b), (b, c), (c, a)):
        inside = inside & (xp.sum(xp.cross(v - u, proj - u) * n, -1) >= 0)
    d2 = xp.where(inside, h * h / safe_nn, xp.inf)
    for u, v in ((a, b), (b, c), (c, a)):
        e = v - u
        t = xp.clip(xp.sum((q - u) * e, -1) / xp.maximum(xp.sum(e * e, -1), 1e-30), 0.0, 1.0)
        r = q - (u + t[..., None] * e)
        d2 = xp.minimum(d2, xp.sum(r * r, -1))
    return d2


def point_triangle_distance(p, tri):
    """Exact distances (P,) from points p (P, 3) to the nearest of triangles tri (F, 3, 3) (jnp,
    brute force over all triangles, in chunks of 128 points)."""
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]  # (1, F, 3)

    def one_chunk(q):  # (C, 3) -> (C,)
        return jnp.sqrt(jnp.min(_point_triangle_d2(q[:, None], a, b, c, jnp), axis=1))

    size = 128
    pad = (-len(p)) % size
    q = jnp.concatenate([p, jnp.broadcast_to(p[:1], (pad, 3))]).reshape(-1, size, 3)
    return jax.lax.map(one_chunk, q).reshape(-1)[:len(p)]


_point_triangle_distance = jax.jit(point_triangle_distance)


@jax.jit
def _candidate_distance(p, tri, cand):
    """Distances (P,) from p (P, 3) to the nearest of its candidate triangles tri[cand] (P, K)."""
    t = tri[cand]  # (P, K, 3, 3)
    d2 = _point_triangle_d2(p[:, None], t[..., 0, :], t[..., 1, :], t[..., 2, :], jnp)
    return jnp.sqrt(jnp.min(d2, axis=1))


def _bucket(n: int, least: int = 256) -> int:
    """n rounded up to a power of two (at least `least`): the array sizes the fit-quality programs
    are compiled for, so that meshes of similar sizes share one compilation."""
    return max(least, 1 << max(int(n) - 1, 0).bit_length())


def _padded(a, n):
    """a padded to n rows with copies of its first (harmless in a min over rows or triangles)."""
    return np.concatenate([a, np.broadcast_to(a[:1], (n - len(a), *a.shape[1:]))]) if n > len(a) else a


def point_mesh_distance(points, tri, k: int = 32, num_big: int = 64):
    """Exact distances (P,) from points (P, 3) to a triangle soup tri (F, 3, 3) (float32 math).

    Candidates per point: the `num_big` largest triangles and, of the others, the k with the
    nearest centroids (cKDTree). A point for which an unchecked triangle could still be nearer
    (k-th centroid distance - largest unchecked-triangle radius < the distance found) falls back to
    the brute-force search over all triangles (in blocks of 1024 points). The programs see k + num_big
    candidates and triangle soups padded to power-of-two sizes with repeats, so meshes of similar
    sizes share their compilation.
    """
    points, tri = np.asarray(points, np.float64), np.asarray(tri, np.float64)
    c = tri.reshape(-1, 3).mean(0)  # work about the mesh centre: float32 keeps mm precision
    points, tri = points - c, tri - c
    cen = tri.mean(1)  # (F, 3)
    rad = np.linalg.norm(tri - cen[:, None], axis=-1).max(1)  # (F,) centroid-vertex radius
    order = np.argsort(-rad)
    nb = min(num_big, len(tri) // 4)
    big, small = order[:nb], order[nb:]
    kk = min(k, len(small))
    dk, idx = cKDTree(cen[small]).query(points, k=kk)  # (P, kk)
    dk, idx = dk.reshape(len(points), kk), small[idx.reshape(len(points), kk)]
    idx = np.resize(idx.T, (k, len(points))).T  # k columns (repeats are harmless)
    big = np.resize(big, num_big) if nb else np.resize(order, num_big)
    cand = np.concatenate([idx, np.broadcast_to(big, (len(points), num_big))], 1)
    soup = jnp.asarray(_padded(tri, _bucket(len(tri))), jnp.float32)
    d = np.asarray(_candidate_distance(jnp.asarray(points, jnp.float32), soup,
                                       jnp.asarray(cand, jnp.int32)), np.float64)
    unsure = (kk < len(small)) & (dk[:, -1] - rad[small].max() < d)
    if unsure.any():
        q = points[unsure]
        blocks = [q[i:i + 1024] for i in range(0, len(q), 1024)]
        d[unsure] = np.concatenate([np.asarray(_point_triangle_distance(
            jnp.asarray(_padded(b, 1024), jnp.float32), soup))[:len(b)] for b in blocks])
    return d


def fit_quality(verts_a, faces_a, verts_b, faces_b, n: int = 10000, seed: int = 0):
    """(symmetric Chamfer, p95) between two meshes, in their units.

    Chamfer = (mean_{a ~ A} d(a, B) + mean_{b ~ B} d(b, A)) / 2 over n area-uniform samples of each
    surface, d the exact point-to-surface distance; p95 = 95th percentile of all 2n distances.
    """
    rng = np.random.default_rng(seed)
    dists = []
    for (vs, fs), (vt, ft) in (((verts_a, faces_a), (verts_b, faces_b)),
                               ((verts_b, faces_b), (verts_a, faces_a))):
        pts = _sample_np(rng, np.asarray(vs, np.float64), np.asarray(fs), n)
        dists.append(point_mesh_distance(pts, np.asarray(vt, np.float64)[np.asarray(ft)]))
    return float(0.5 * (dists[0].mean() + dists[1].mean())), float(np.percentile(
        np.concatenate(dists), 95))


def _sample_np(rng, verts, faces, n):
    """n area-uniform surface samples (numpy)."""
    area = face_areas(verts, faces)
    f = rng.choice(len(faces), size=n, p=area / area.sum())
    r = rng.uniform(size=(n, 2))
    s = np.sqrt(r[:, :1])
    w = np.concatenate([1 - s, s * (1 - r[:, 1:]), s * r[:, 1:]], -1)
    return np.einsum("nk,nkc->nc", w, verts[faces[f]])


# ---------------------------------------------------------------------------------------------
# On-disk cache

CACHE_VERSION = 1  # bump when the optimisation changes its results


def cache_root():
    """$SGF_JAX_CACHE, else ~/.cache/sgf_jax (sgf_jax.runtime.cache_root)."""
    from sgf_jax import runtime
    return runtime.cache_root()


def cache_key(verts, faces, settings: RegisterSettings) -> str:
    """Hex digest of the mesh (float64 vertices, int64 faces) and every setting."""
    import hashlib
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(verts, np.float64).tobytes())
    h.update(np.ascontiguousarray(faces, np.int64).tobytes())
    h.update(repr((CACHE_VERSION, dataclasses.astuple(settings))).encode())
    return h.hexdigest()[:20]


def approximate_cached(name: str, verts, faces, level: int = 4, iters: int = 2000,
                       cache_dir=None, settings: RegisterSettings | None = None,
                       progress: bool = False) -> Approximation:
    """`register` one mesh, or load its result from `cache_dir` (default `cache_root()/objects`).

    The file is `<name>-<cache_key>.npz`, keyed by the mesh and all settings, written atomically
    (concurrent processes never read half a file).
    """
    return approximate_cached_many({name: (verts, faces)}, level, iters, cache_dir, settings,
                                   progress)[name]


def approximate_cached_many(meshes: dict, level: int = 4, iters: int = 2000, cache_dir=None,
                            settings: RegisterSettings | None = None,
                            progress: bool = False) -> dict:
    """{name: (verts, faces)} -> {name: Approximation}; the uncached ones register in one batch."""
    import pathlib
    s = dataclasses.replace(settings or RegisterSettings(), level=level, iters=iters)
    root = pathlib.Path(cache_dir).expanduser() if cache_dir else cache_root() / "objects"
    paths = {n: root / f"{n}-{cache_key(v, f, s)}.npz" for n, (v, f) in meshes.items()}
    out = {}

    def read_cached():
        for n, p in paths.items():
            if n not in out and p.exists():
                with np.load(p) as z:
                    out[n] = Approximation(z["verts"], float(z["scale"]), z["translation"],
                                           float(z["chamfer_mm"]), float(z["p95_mm"]))
        return [n for n in meshes if n not in out]

    if read_cached():
        root.mkdir(parents=True, exist_ok=True)
        # one registration per entry: threads (grain's prefetch) and processes (workers, ranks)
        # that miss the same entries wait here and read what the first one wrote
        with cache_lock(root / ".register.lock", f"registering {len(meshes)} object meshes"):
            todo = read_cached()
            if todo:
                log.info("registering %d object mesh(es) to the level-%d sphere, %d iterations "
                         "(once: kept in %s)", len(todo), level, iters, root)
                start = time.perf_counter()
                res = register([meshes[n] for n in todo], level, iters, s.seed, names=todo,
                               settings=s, progress=progress)
                log.info("registered the %d in %.0f s", len(todo), time.perf_counter() - start)
                for n, r in zip(todo, res):
                    out[n] = r
                    fd, tmp = tempfile.mkstemp(dir=root, prefix=f".{n}-", suffix=".npz")
                    os.close(fd)
                    np.savez(tmp, **r._asdict())
                    os.replace(tmp, paths[n])  # atomic: readers see the whole file or none
    return {n: out[n] for n in meshes}
