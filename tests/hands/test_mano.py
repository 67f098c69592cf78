"""The chumpy-free MANO layer on a fake model with MANO's file layout (sgf_jax.hands.mano)."""
import pickle
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sgf_jax.data.fixtures import fake_mano_arrays, write_fake_mano
from sgf_jax.hands import mano as M
from sgf_jax.io.pickles import UnsafePickleError
from tests.hands.reference import chain_skinning


# ------------------------------------------------------------------ chumpy look-alikes for pickling

def _chumpy_modules():
    """Modules 'chumpy', 'chumpy.ch', 'chumpy.reordering', 'scipy.sparse.csc' with stand-ins
    whose pickles name the same classes as a real (Python 2 era) MANO file."""
    mods = {n: types.ModuleType(n) for n in ("chumpy", "chumpy.ch", "chumpy.reordering", "scipy.sparse.csc")}

    def make(module, name, fields):
        def init(self, *args):
            self._dirty_vars, self._itr, self._depends_on_deps = set(), None, {}
            self._make_dense = self._make_sparse = False
            for k, v in zip(fields, args):
                setattr(self, k, v)
        cls = type(name, (object,), {"__init__": init})
        cls.__module__, cls.__qualname__ = module, name
        setattr(mods[module], name, cls)
        return cls

    Ch = make("chumpy.ch", "Ch", ("x",))
    Select = make("chumpy.reordering", "Select", ("a", "idxs", "preferred_shape"))
    Reshape = make("chumpy.reordering", "Reshape", ("a", "newshape"))

    def csc_init(self, dense):
        nz = [np.nonzero(dense[:, c])[0] for c in range(dense.shape[1])]
        self.indices = np.concatenate(nz).astype(np.int32)
        self.data = np.concatenate([dense[r, c] for c, r in enumerate(nz)])
        self.indptr = np.r_[0, np.cumsum([len(r) for r in nz])].astype(np.int32)
        self._shape, self.maxprint = dense.shape, 50
    csc = type("csc_matrix", (object,), {"__init__": csc_init})
    csc.__module__, csc.__qualname__ = "scipy.sparse.csc", "csc_matrix"
    mods["scipy.sparse.csc"].csc_matrix = csc
    return mods, Ch, Select, Reshape, csc


def write_chumpy_mano(path, side="right", seed=0, **override):
    """A MANO pickle whose arrays are chumpy objects (Ch, Select, Reshape) and an old-style csc."""
    a = fake_mano_arrays(side, seed)
    a.update(override)
    mods, Ch, Select, Reshape, csc = _chumpy_modules()
    saved = {n: sys.modules.get(n) for n in mods}
    sys.modules.update(mods)
    try:
        v = a["v_template"]
        perm = np.random.default_rng(1).permutation(v.size)  # Select(a=Ch(shuffled), idxs=inverse)
        shuffled = np.empty(v.size)
        shuffled[perm] = v.ravel()
        a["v_template"] = Select(Ch(shuffled), perm, v.shape)
        a["shapedirs"] = Ch(a["shapedirs"])
        a["posedirs"] = Reshape(Ch(a["posedirs"].ravel()), a["posedirs"].shape)
        a["J_regressor"] = csc(a["J_regressor"])
        with open(path, "wb") as f:
            pickle.dump(a, f, protocol=2)
    finally:
        for n, m in saved.items():
            if m is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = m


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mano")
    for side in ("right", "left"):
        write_chumpy_mano(d / f"MANO_{side.upper()}.pkl", side)
    return str(d)


# ------------------------------------------------------------------ plain numpy reference

def reference_lbs(a, pose48, betas, trans_m, tips):
    """Textbook MANO in float64 with 4x4 matrices, one joint at a time (no shared code)."""
    parents = np.r_[-1, a["kintree_table"][0, 1:]].astype(int)
    v_shaped = a["v_template"] + a["shapedirs"].dot(betas)
    Jr = a["J_regressor"].dot(v_shaped)
    R = Rotation.from_rotvec(pose48.reshape(16, 3)).as_matrix()
    v_posed = v_shaped + a["posedirs"].dot(np.concatenate([(r - np.eye(3)).ravel() for r in R[1:]]))
    verts, joints = chain_skinning(v_posed, Jr, R, a["weights"], parents)
    return verts + trans_m, joints + trans_m, (verts + trans_m)[list(tips)]


@pytest.mark.parametrize("side,pose_type,flat,use_jit", [
    ("right", "axis_angle", True, True), ("left", "pca", False, True),
    ("left", "axis_angle", False, False), ("right", "pca", True, False)])
def test_jax_layer_equals_numpy_reference(mano_dir, side, pose_type, flat, use_jit):
    model = M.ManoModel(mano_dir=mano_dir, side=side, flat_hand_mean=flat,
                        num_pca_comps=45 if flat else 12)
    a = fake_mano_arrays(side)
    rng = np.random.default_rng(3)
    B = 3
    n = 48 if pose_type == "axis_angle" else 3 + model.settings.num_pca_comps
    pose = rng.normal(size=(B, n)) * 0.4
    pose[0] = 0.0  # the zero rotation (Rodrigues' small-angle branch)
    betas, trans = rng.normal(size=(B, 10)), rng.normal(size=(B, 3)) * 50
    verts_np, joints_np = model.forward(pose, betas, trans, pose_type)  # the numpy path
    verts, joints = verts_np, joints_np
    if use_jit:  # the jnp path under jit + vmap
        fn = jax.jit(jax.vmap(lambda p, b, t: model.forward(p, b, t, pose_type)))
        verts, joints = (np.asarray(x) for x in fn(jnp.asarray(pose, jnp.float32),
                                                    jnp.asarray(betas, jnp.float32),
                                                    jnp.asarray(trans, jnp.float32)))
    for b in range(B):
        full = pose[b]
        if pose_type == "pca":
            full = np.r_[full[:3], full[3:] @ a["hands_components"][: n - 3]]
        full = full + np.r_[np.zeros(3), np.zeros(45) if flat else a["hands_mean"]]
        rv, rj, rt = reference_lbs(a, full, betas[b], trans[b] / 1000.0, model.tip_vertex_ids)
        np.testing.assert_allclose(verts[b] / 1000.0, rv, atol=1e-5)  # metres: 0.01 mm
        np.testing.assert_allclose(verts_np[b] / 1000.0, rv, atol=1e-5)
        from sgf_jax.hands.joints import mano16_to_canonical
        np.testing.assert_allclose(joints[b] / 1000.0, mano16_to_canonical(rj, rt), atol=1e-5)
        np.testing.assert_allclose(joints_np[b] / 1000.0, mano16_to_canonical(rj, rt), atol=1e-5)


def test_hand_model_interface_and_registry(mano_dir, monkeypatch):
    monkeypatch.setenv(M.ENV_VAR, mano_dir)
    from sgf_jax.hands import HandModel, get_hand_model
    model = get_hand_model("mano")
    assert isinstance(model, HandModel)
    assert get_hand_model("mano", mano_path=mano_dir + "/MANO_RIGHT.pkl").path == model.path
    assert model.name == "mano" and model.num_verts == 778 and model.num_betas == 10
    assert model.faces.shape == (1538, 3) and model.faces.dtype == np.int32
    assert model.joint_regressor.shape == (16, 778)
    np.testing.assert_allclose(model.template_verts, fake_mano_arrays()["v_template"] * 1000, atol=1e-3)
    v, j = model(np.zeros(48), np.zeros(10), np.zeros(3))
    np.testing.assert_allclose(v, model.template_verts, atol=1e-3)
    assert j.shape == (21, 3)
    np.testing.assert_allclose(j[4], v[744], atol=1e-4)  # HO-3D thumb tip is vertex 744
    # grad through the layer is finite at the zero pose
    g = jax.jit(jax.grad(lambda p: model(p, jnp.zeros(10), jnp.zeros(3))[1].sum()))(jnp.zeros(48))
    assert np.all(np.isfinite(np.asarray(g)))


def test_plain_numpy_pickle_with_modern_sparse_loads(tmp_path):
    write_fake_mano(str(tmp_path), sides=("right",))
    model = M.ManoModel(mano_dir=str(tmp_path), fingertips="manopth")
    np.testing.assert_allclose(model.joint_regressor, fake_mano_arrays()["J_regressor"], atol=1e-7)
    assert model.tip_vertex_ids.tolist() == [745, 317, 444, 556, 673]


def test_missing_file_says_where_to_get_mano(tmp_path, monkeypatch):
    monkeypatch.delenv(M.ENV_VAR, raising=False)
    with pytest.raises(M.ManoFileError, match=r"mano\.is\.tue\.mpg\.de.*SGF_JAX_MANO_DIR") as err:
        M.ManoModel()
    assert "--config.data.mano_path=FOLDER" in str(err.value)  # the config key that exists
    from sgf_jax import config as config_lib
    assert "mano_path" in config_lib.load_config("configs/ho3d_v3.py").data
    with pytest.raises(M.ManoFileError, match=r"MANO_LEFT\.pkl not found.*redistribution"):
        M.ManoModel(mano_dir=str(tmp_path), side="left")


def test_wrong_shapes_name_the_key(tmp_path):
    write_chumpy_mano(tmp_path / "MANO_RIGHT.pkl", shapedirs=np.zeros((778, 3, 9)))
    M.load_mano_arrays.cache_clear()
    with pytest.raises(ValueError, match=r"'shapedirs' has shape \(778, 3, 9\), expected \(778, 3, 10\)"):
        M.ManoModel(mano_dir=str(tmp_path))


def test_other_classes_in_a_mano_file_are_refused(tmp_path):
    class Payload:
        def __reduce__(self):
            return (eval, ("1 + 1",))
    a = fake_mano_arrays()
    a["extra"] = Payload()
    with open(tmp_path / "MANO_RIGHT.pkl", "wb") as f:
        pickle.dump(a, f, protocol=2)
    with pytest.raises(UnsafePickleError, match=r"MANO_RIGHT\.pkl.*(__builtin__|builtins)\.eval"):
        M.ManoModel(mano_dir=str(tmp_path))
