"""YCB models -> cached sphere approximations (sgf_jax.data.ycb); the registration is faked here
(its own tests live with sgf_jax.objects), so this checks naming, units, caching and errors."""
import numpy as np
import pytest

from sgf_jax.data import fixtures as fx
from sgf_jax.data import ycb


@pytest.fixture
def models(tmp_path):
    bv, bf = fx.box_mesh()
    fx.write_obj(str(tmp_path / "models" / fx.BOX_NAME / "textured_simple.obj"), bv, bf)
    return str(tmp_path / "models")


def test_registers_once_then_reads_the_cache(models, tmp_path, monkeypatch):
    calls = []

    def fake_register(meshes, level, iters, names=None, **kw):
        from sgf_jax.geometry.icosphere import icosphere
        from sgf_jax.objects.approximation import Approximation
        calls.append((names, level, iters, [v.max() for v, _ in meshes]))
        unit = icosphere(level)[0]
        return [Approximation(unit * np.abs(v).max(), 1.0, np.zeros(3, np.float32), 0.5, 1.0)
                for v, _ in meshes]

    monkeypatch.setattr("sgf_jax.objects.approximation.register", fake_register)
    s = ycb.YcbSettings(models_dir=models, cache_dir=str(tmp_path / "cache"), level=1, iters=3)
    objs = ycb.YcbObjects(s)
    v = objs.approximation(fx.BOX_NAME)
    assert v.shape == (42, 3) and len(calls) == 1
    assert calls[0][:3] == ([fx.BOX_NAME], 1, 3) and np.isclose(calls[0][3][0], 40.0)  # metres -> mm
    np.testing.assert_allclose(objs.corners_rest(fx.BOX_NAME)[7], [30, 40, 25], atol=1e-4)
    again = ycb.YcbObjects(s)
    np.testing.assert_array_equal(again.approximation(fx.BOX_NAME), v)
    assert len(calls) == 1  # served from the cache
    other_level = ycb.YcbObjects(ycb.YcbSettings(models_dir=models, cache_dir=s.cache_dir, level=2, iters=3))
    other_level.approximation(fx.BOX_NAME)
    assert len(calls) == 2  # a different setting is a different cache entry


def test_unknown_or_missing_objects(models, tmp_path):
    objs = ycb.YcbObjects(ycb.YcbSettings(models_dir=models, cache_dir=str(tmp_path / "c")))
    with pytest.raises(ValueError, match="unknown YCB object name 'cheese'"):
        objs.approximation("cheese")
    with pytest.raises(FileNotFoundError, match="025_mug/textured_simple.obj"):
        objs.mesh_path("025_mug")
    with pytest.raises(FileNotFoundError, match="YCB models folder"):
        ycb.YcbObjects(ycb.YcbSettings(models_dir=str(tmp_path / "none")))
    assert ycb.object_id("003_cracker_box") == 2
