import os
import select
import signal

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.objects import approximation as ap

FAST = ap.RegisterSettings(num_samples=1500, eval_samples=3000)


def test_laplacian_and_normal_terms_equal_numpy_references():
    verts, faces = icosphere(1)
    verts = verts + np.random.default_rng(0).normal(scale=0.05, size=verts.shape).astype(np.float32)
    tmpl = ap.make_template(verts, faces)
    # uniform Laplacian: mean over vertices of |mean of neighbours - v|
    nbrs = [set() for _ in verts]
    for a, b, c in faces:
        for i, j in ((a, b), (b, c), (c, a)):
            nbrs[i].add(j)
            nbrs[j].add(i)
    lap_ref = np.mean([np.linalg.norm(verts[sorted(n)].mean(0) - v) for n, v in zip(nbrs, verts)])
    lap = ap.laplacian_loss(verts, tmpl.nbrs, tmpl.nbr_w)
    np.testing.assert_allclose(float(lap), lap_ref, rtol=1e-5)
    # normal consistency: mean over edges of 1 - cos between the normals of its two faces
    edge_faces = {}
    for fi, (a, b, c) in enumerate(faces):
        for i, j in ((a, b), (b, c), (c, a)):
            edge_faces.setdefault((min(i, j), max(i, j)), []).append(fi)
    normals = [np.cross(verts[b] - verts[a], verts[c] - verts[a]) for a, b, c in faces]
    nc_ref = np.mean([1 - normals[f0] @ normals[f1] / np.linalg.norm(normals[f0])
                      / np.linalg.norm(normals[f1]) for f0, f1 in edge_faces.values()])
    nc = ap.normal_consistency_loss(verts, faces, tmpl.face_pairs)
    np.testing.assert_allclose(float(nc), nc_ref, rtol=1e-5)
    assert len(tmpl.face_pairs) == len(edge_faces)
    # edge length: mean squared length over unique edges
    e_ref = np.mean([np.sum((verts[i] - verts[j]) ** 2) for i, j in edge_faces])
    np.testing.assert_allclose(float(ap.edge_loss(verts, tmpl.edges)), e_ref, rtol=1e-5)


def test_chamfer_nn_methods_agree_and_gradient_flows():
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(300, 3)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(200, 3)), jnp.float32)
    d = np.linalg.norm(np.asarray(x)[:, None] - np.asarray(y)[None], axis=-1) ** 2
    ref = d.min(1).mean() + d.min(0).mean()
    for method in ("dense", "kdtree"):
        np.testing.assert_allclose(float(ap.chamfer_loss(x, y, method)), ref, rtol=1e-5)
    g = jax.grad(ap.chamfer_loss)(x, y)
    assert np.all(np.isfinite(np.asarray(g))) and np.abs(np.asarray(g)).sum() > 0
    batched = jax.vmap(lambda a, b: ap.chamfer_loss(a, b, "kdtree"))(jnp.stack([x, x]),
                                                                      jnp.stack([y, y]))
    np.testing.assert_allclose(np.asarray(batched), ref, rtol=1e-5)



def test_kdtree_search_on_several_threads_finds_the_same_neighbours(monkeypatch):
    rng = np.random.default_rng(2)
    x = rng.normal(size=(3, 400, 3)).astype(np.float32)  # three objects' samples
    y = rng.normal(size=(3, 300, 3)).astype(np.float32)
    d = np.sum((x[:, :, None] - y[:, None]) ** 2, -1)  # (3, 400, 300)
    for threads in (1, 2, 4):
        monkeypatch.setattr(ap, "KDTREE_THREADS", threads)
        ixy, iyx = ap._kdtree_nn(x, y)
        assert ixy.shape == (3, 400) and iyx.shape == (3, 300)
        np.testing.assert_array_equal(ixy, d.argmin(2))
        np.testing.assert_array_equal(iyx, d.argmin(1))


@pytest.mark.parametrize("mesh", ["box", "cylinder", "icosphere"])
def test_point_mesh_distance_equals_brute_force(mesh):
    """Candidates, fallback blocks and the padded (power-of-two) soups change nothing: equal to
    numpy's exact distance to every triangle, for points on, near, inside and far from the mesh."""
    m = {"box": trimesh.creation.box((40.0, 60.0, 20.0)),  # 12 faces: every triangle a candidate
         "cylinder": trimesh.creation.cylinder(radius=30.0, height=90.0, sections=40),
         "icosphere": trimesh.creation.icosphere(3, radius=50.0)}[mesh]
    tri = np.asarray(m.vertices)[np.asarray(m.faces)]
    rng = np.random.default_rng(3)
    pts = np.concatenate([m.sample(300) + rng.normal(scale=2.0, size=(300, 3)),
                          rng.uniform(-200.0, 200.0, size=(1500, 3)),  # far: many fall back
                          rng.normal(scale=5.0, size=(200, 3))])  # inside
    ref = np.sqrt(np.min(ap._point_triangle_d2(pts[:, None], tri[None, :, 0], tri[None, :, 1],
                                               tri[None, :, 2], np), axis=1))
    got = ap.point_mesh_distance(pts, tri)
    assert got.shape == (2000,)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)


SPHERE_R = 60.0


@pytest.fixture(scope="module")
def registered():
    """One batched registration (one compiled program) of a sphere, a box, a cylinder and an open
    (non-watertight) box at level 3."""
    sv, sf = icosphere(3)
    box = trimesh.creation.box((100.0, 150.0, 60.0))
    cyl = trimesh.creation.cylinder(radius=35.0, height=150.0, sections=48)
    open_box = trimesh.creation.box((80.0, 80.0, 80.0))
    meshes = {"sphere": (sv * SPHERE_R + 5.0, sf), "box": (box.vertices, box.faces),
              "cylinder": (cyl.vertices, cyl.faces),
              "open_box": (open_box.vertices, open_box.faces[2:])}  # one side removed
    res = ap.register(list(meshes.values()), level=3, iters=120, settings=FAST,
                      names=list(meshes))
    return dict(zip(meshes, res)), meshes


def test_sphere_registers_to_itself_with_near_zero_displacement(registered):
    res, meshes = registered
    r = res["sphere"]
    disp = np.linalg.norm(r.verts - meshes["sphere"][0], axis=-1)
    # the edge-length term shrinks a sphere by about (edge length)^2 / 2 of its radius at
    # equilibrium (1% at level 3, 0.3% at level 4): "near zero" means below 2% of the radius
    assert disp.mean() < 0.02 * SPHERE_R, disp.mean()
    assert r.chamfer_mm < 1.5 and abs(r.scale - SPHERE_R) < 1e-3


def test_box_and_cylinder_reach_two_mm(registered):
    res, _ = registered
    for name in ("box", "cylinder"):
        r = res[name]
        assert r.verts.shape == (642, 3) and r.verts.dtype == np.float32
        assert r.chamfer_mm <= 2.0, (name, r.chamfer_mm)
        assert r.p95_mm < 8.0, (name, r.p95_mm)


def test_non_watertight_mesh_registers(registered):
    res, _ = registered
    r = res["open_box"]
    assert np.all(np.isfinite(r.verts)) and r.chamfer_mm < 5.0


@pytest.mark.parametrize("verts, faces, match", [
    (np.zeros((0, 3)), np.zeros((0, 3), int), "no vertices|V > 0"),
    (np.eye(3), np.zeros((0, 3), int), "no faces"),
    (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), np.array([[0, 1, 2]]), "degenerate"),
    (np.eye(3), np.array([[0, 1, 3]]), "face indices"),
    (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]]), "NaN"),
])
def test_bad_inputs_raise_naming_the_mesh(verts, faces, match):
    with pytest.raises(ValueError, match=match) as err:
        ap.register([(verts, faces)], level=1, iters=1, names=["bad_mug"])
    assert "bad_mug" in str(err.value)


def test_fit_quality_is_exact_for_identical_and_offset_meshes():
    box = trimesh.creation.box((50.0, 50.0, 50.0))
    ch, p95 = ap.fit_quality(box.vertices, box.faces, box.vertices, box.faces, n=2000)
    assert ch < 1e-3 and p95 < 1e-3
    big = trimesh.creation.box((54.0, 54.0, 54.0))  # every face 2 mm further out
    ch, p95 = ap.fit_quality(box.vertices, box.faces, big.vertices, big.faces, n=2000)
    assert 1.9 < ch < 2.3 and 1.9 < p95 < 3.0


def test_approximate_cached_writes_then_reads(tmp_path, monkeypatch):
    monkeypatch.setenv("SGF_JAX_CACHE", str(tmp_path))
    box = trimesh.creation.box((40.0, 50.0, 60.0))
    s = ap.RegisterSettings(num_samples=300, eval_samples=500)
    first = ap.approximate_cached("tiny_box", box.vertices, box.faces, level=0, iters=3, settings=s)
    files = list((tmp_path / "objects").glob("tiny_box-*.npz"))
    assert len(files) == 1
    again = ap.approximate_cached("tiny_box", box.vertices, box.faces, level=0, iters=3, settings=s)
    np.testing.assert_array_equal(again.verts, first.verts)
    assert again.chamfer_mm == first.chamfer_mm
    ap.approximate_cached("tiny_box", box.vertices, box.faces, level=0, iters=4, settings=s)
    assert len(list((tmp_path / "objects").glob("tiny_box-*.npz"))) == 2  # settings are keyed


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
@pytest.mark.filterwarnings("ignore:os.fork():RuntimeWarning")  # JAX's warning; the child runs no JAX
def test_kdtree_search_runs_in_a_forked_child(monkeypatch):
    """A child forked after the parent's thread pool started builds its own (the parent's pool
    threads do not exist there: submitting to its pool would wait forever)."""
    monkeypatch.setattr(ap, "KDTREE_THREADS", 2)
    rng = np.random.default_rng(4)
    x, y = rng.normal(size=(2, 50, 3)), rng.normal(size=(2, 40, 3))
    ref = ap._kdtree_nn(x, y)  # starts the pool here
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: the same search, its answer through the pipe, then exit at once
        try:
            got = ap._kdtree_nn(x, y)
            ok = all(np.array_equal(a, b) for a, b in zip(got, ref))
            os.write(write, b"1" if ok else b"0")
        finally:
            os._exit(0)
    os.close(write)
    ready, _, _ = select.select([read], [], [], 30.0)
    answer = os.read(read, 1) if ready else b""
    os.close(read)
    if not ready:
        os.kill(pid, signal.SIGKILL)
    os.waitpid(pid, 0)
    assert answer == b"1", "the forked child's search hung or differed"


def test_threads_that_miss_the_cache_at_once_register_once(tmp_path, monkeypatch):
    """grain's loader reads frames from several threads (and workers from several processes): the
    first to miss a cached shape registers it, the others wait and read its file; no temporary
    file is left behind."""
    import threading
    import time

    calls = []

    def fake_register(meshes, level, iters, seed=0, names=None, settings=None, progress=False):
        calls.append(list(names))
        time.sleep(0.2)  # long enough for every thread to arrive meanwhile
        return [ap.Approximation(np.full((12, 3), i, np.float32), 1.0, np.zeros(3, np.float32),
                                 0.5, 1.0) for i in range(len(meshes))]

    monkeypatch.setattr(ap, "register", fake_register)
    box = trimesh.creation.box((40.0, 50.0, 60.0))
    meshes = {"a": (box.vertices, box.faces), "b": (box.vertices * 2, box.faces)}
    results = [None] * 8

    def ask(i):
        results[i] = ap.approximate_cached_many(meshes, level=0, iters=3, cache_dir=tmp_path)
    threads = [threading.Thread(target=ask, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == [["a", "b"]]
    for r in results:
        np.testing.assert_array_equal(r["b"].verts, 1.0)
    assert sorted(p.name.split("-")[0] for p in tmp_path.iterdir()) == [".register.lock", "a", "b"]
