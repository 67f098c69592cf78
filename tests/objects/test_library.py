"""The procedural object library: >= 10 watertight YCB-like objects, sizes, split, signed distance."""
import numpy as np
import pytest
import trimesh

from sgf_jax.objects.library import (OBJECT_NAMES, SEEN_OBJECTS, UNSEEN_OBJECTS, get_object,
                                     object_table, sdf_gradient, sphere_vertices, split_object_ids)


def test_at_least_ten_watertight_objects_of_ycb_size():
    assert len(OBJECT_NAMES) >= 10
    for row in object_table():
        obj = get_object(row["name"])
        mesh = obj.mesh
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, row
        ext = np.sort(obj.extents)
        assert ext[-1] <= 190.0 and ext[0] >= 15.0, row  # fits the 200 mm cube with the hand
        np.testing.assert_allclose(mesh.bounds.mean(0), 0.0, atol=1e-6)  # bbox centred
        np.testing.assert_allclose(obj.corners.max(0), mesh.bounds[1], atol=1e-4)


def test_split_is_fixed_and_disjoint():
    assert set(SEEN_OBJECTS).isdisjoint(UNSEEN_OBJECTS)
    assert set(SEEN_OBJECTS) | set(UNSEEN_OBJECTS) == set(OBJECT_NAMES)
    assert len(SEEN_OBJECTS) >= 8 and len(UNSEEN_OBJECTS) >= 3
    assert set(split_object_ids("seen")).isdisjoint(split_object_ids("unseen"))
    with pytest.raises(ValueError, match="object split"):
        split_object_ids("everything")
    with pytest.raises(ValueError, match="unknown object"):
        get_object("teapot")


def test_deterministic_build():
    a = get_object("banana").mesh
    get_object.cache_clear()
    b = get_object("banana").mesh
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)


@pytest.mark.parametrize("name", OBJECT_NAMES)
def test_signed_distance_matches_mesh(name):
    obj = get_object(name)
    pts, face = trimesh.sample.sample_surface(obj.mesh, 400, seed=0)
    tol = 0.5 if name != "banana" else 1.0  # banana: approximate sdf (tapered bend)
    assert np.abs(obj.sdf(pts)).max() < tol
    normals = obj.mesh.face_normals[face]
    assert (obj.sdf(pts + 3.0 * normals) > 1.5).mean() > 0.97
    assert (obj.sdf(pts - 1.5 * normals) < 0.0).mean() > 0.95
    g = sdf_gradient(obj, pts + 2.0 * normals)
    assert (np.einsum("ij,ij->i", g, normals) > 0.5).mean() > 0.95


def test_interim_sphere_mapping_lies_on_the_surface():
    verts = sphere_vertices(["mug", "banana", "sugar_box"], level=2, method="project")
    for name, v in zip(["mug", "banana", "sugar_box"], verts):
        assert v.shape == (162, 3) and v.dtype == np.float32
        assert np.abs(get_object(name).sdf(v)).max() < 1.0
    with pytest.raises(ValueError, match="sphere method"):
        sphere_vertices(["mug"], method="guess")


def test_registered_sphere_shapes_are_cached_on_disk(tmp_path, monkeypatch):
    from sgf_jax.objects import approximation, library
    if not hasattr(approximation, "approximate_cached_many"):
        pytest.skip("sgf_jax.objects.approximation has no on-disk cache")
    monkeypatch.setenv("SGF_JAX_CACHE", str(tmp_path))
    monkeypatch.setattr(library, "_SPHERE_CACHE", {})
    (first,) = sphere_vertices(["orange"], level=1, iters=3, method="register")
    assert len(list((tmp_path / "objects").glob("orange-*"))) == 1 and first.shape == (42, 3)
    assert np.abs(get_object("orange").sdf(first)).mean() < 15.0  # 3 iterations: rough

    def no_register(*args, **kwargs):
        raise AssertionError("registered again instead of reading the cache")

    monkeypatch.setattr(library, "_SPHERE_CACHE", {})
    monkeypatch.setattr(approximation, "register", no_register)
    (again,) = sphere_vertices(["orange"], level=1, iters=3, method="register")
    np.testing.assert_array_equal(first, again)


def _revolved_sdf_reference(profile, p):
    """The revolved solid's signed distance, one profile segment at a time (the definition)."""
    prof = np.asarray(profile, np.float64)
    qr, qz = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2), p[:, 2]
    dist2 = np.full(len(p), np.inf)
    for a, b in zip(prof[:-1], prof[1:]):
        abr, abz = b[0] - a[0], b[1] - a[1]
        t = np.clip(((qr - a[0]) * abr + (qz - a[1]) * abz) / (abr * abr + abz * abz), 0, 1)
        dist2 = np.minimum(dist2, (qr - a[0] - t * abr) ** 2 + (qz - a[1] - t * abz) ** 2)
    crossings = np.zeros(len(p), np.int32)
    for a, b in zip(prof, np.concatenate([prof[1:], prof[:1]])):  # + the axis, closing it
        if a[1] != b[1]:
            xc = a[0] + (qz - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            crossings += ((a[1] > qz) != (b[1] > qz)) & (qr < xc)
    return np.where(crossings % 2 == 1, -np.sqrt(dist2), np.sqrt(dist2))


def test_revolved_sdf_equals_the_segment_by_segment_definition():
    from sgf_jax.objects.library import _revolved
    cup = [[0, -50], [36, -50], [40, -46], [40, 50], [38.5, 50], [38.5, -44], [0, -44]]
    rng = np.random.default_rng(0)
    star = np.stack([np.r_[0, rng.uniform(5, 60, 9), 0],  # radii in and out, z rising
                     np.r_[-60, np.sort(rng.uniform(-55, 55, 9)), 60]], 1)
    for profile in (cup, star):
        _, sdf = _revolved(profile)
        p = rng.normal(0.0, 50.0, (20_000, 3))  # more than one block of rows
        p[:10, :2] = 0.0  # on the axis
        np.testing.assert_array_equal(sdf(p), _revolved_sdf_reference(profile, p))
        assert sdf(np.zeros((0, 3))).shape == (0,)


def test_package_names_are_the_library_s_and_its_command_runs_once():
    """sgf_jax.objects re-exports the library's names lazily, so `python -m sgf_jax.objects.library`
    is not imported a second time beside __main__ (runpy's RuntimeWarning)."""
    import os
    import subprocess
    import sys

    import sgf_jax.objects as objects
    from sgf_jax.objects import library
    assert objects.OBJECT_NAMES is library.OBJECT_NAMES and objects.get_object is library.get_object
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        objects.nope
    res = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-m", "sgf_jax.objects.library", "--help"],
                         capture_output=True, text=True, env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert res.returncode == 0 and "--level" in res.stdout, res.stderr
