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
