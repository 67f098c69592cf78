"""Depth PNG codecs and the allow-list unpicklers (sgf_jax.io)."""
import os
import pickle

import numpy as np
import pytest
from PIL import Image

from sgf_jax.io import images, pickles


def _depth(rng, hw=(48, 64)):
    d = rng.uniform(200.0, 2500.0, size=hw)
    d[rng.random(hw) < 0.1] = 0.0  # missing pixels
    return d


def test_ho3d_depth_round_trip_within_quantisation(tmp_path):
    d = _depth(np.random.default_rng(0))
    path = tmp_path / "0000.png"
    images.write_ho3d_depth(path, d)
    with Image.open(path) as im:
        assert im.mode == "RGB"
    out = images.read_ho3d_depth(path, expected_hw=d.shape)
    assert out.dtype == np.float32 and out.shape == d.shape
    assert np.abs(out - d).max() <= images.HO3D_DEPTH_STEP_MM / 2 + 1e-3
    assert np.all(out[d == 0] == 0)


def test_ho3d_decode_casts_before_multiply():
    # G = 200: uint8 * 256 would wrap under NumPy 2; the decoder casts first.
    rgb = np.zeros((1, 2, 3), np.uint8)
    rgb[0, 0] = [17, 200, 0]
    out = images.decode_ho3d_depth(rgb)
    assert np.isclose(out[0, 0], (17 + 256 * 200) * images.HO3D_DEPTH_SCALE * 1000, rtol=1e-6)
    assert out[0, 1] == 0


def test_uint16_depth_round_trip(tmp_path):
    d = _depth(np.random.default_rng(1))
    path = tmp_path / "aligned_depth_to_color_000000.png"
    images.write_uint16_depth(path, d)
    out = images.read_uint16_depth(path, expected_hw=d.shape)
    assert np.abs(out - d).max() <= 0.5 + 1e-6  # 1 mm step


def test_bad_images_name_the_path(tmp_path):
    good = tmp_path / "good.png"
    images.write_ho3d_depth(good, _depth(np.random.default_rng(2)))
    with pytest.raises(images.ImageFormatError, match="expected 640x480"):
        images.read_ho3d_depth(good, expected_hw=(480, 640))
    trunc = tmp_path / "trunc.png"
    trunc.write_bytes(good.read_bytes()[: os.path.getsize(good) // 2])
    with pytest.raises(images.ImageFormatError, match="trunc.png"):
        images.read_ho3d_depth(trunc)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png at all")
    with pytest.raises(images.ImageFormatError, match="junk.png: corrupt"):
        images.read_uint16_depth(junk)
    with pytest.raises(images.ImageFormatError, match="not found"):
        images.read_uint16_depth(tmp_path / "missing.png")
    with pytest.raises(images.ImageFormatError, match="single-channel"):
        images.read_uint16_depth(good)  # a 3-channel HO-3D PNG is not DexYCB depth


def test_meta_pickle_allows_numpy_and_builtins(tmp_path):
    meta = {"handPose": np.arange(48.0), "camMat": np.eye(3, dtype=np.float32), "objName": "025_mug",
            "objLabel": np.int64(7), "flags": {1, 2}, "pair": (1.5, None), "nested": [np.zeros((2, 1))]}
    path = tmp_path / "0000.pkl"
    for protocol in (0, 2, 4):
        path.write_bytes(pickle.dumps(meta, protocol=protocol))
        out = pickles.load_meta_pickle(path)
        assert out["objName"] == "025_mug" and out["flags"] == {1, 2}
        np.testing.assert_array_equal(out["handPose"], meta["handPose"])
        assert out["camMat"].dtype == np.float32 and int(out["objLabel"]) == 7


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo this should never run",))


def test_code_running_pickles_are_refused(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"handPose": _Evil()}, protocol=2))
    for loader in (pickles.load_meta_pickle, pickles.load_mano_pickle):
        with pytest.raises(pickles.UnsafePickleError, match=r"evil\.pkl.*(posix|os)\.system"):
            loader(path)
    # An arbitrary class (not a chumpy one) is refused too, even by the MANO loader.
    path.write_bytes(pickle.dumps({"x": pytest.MonkeyPatch()}, protocol=2))
    with pytest.raises(pickles.UnsafePickleError, match="MonkeyPatch"):
        pickles.load_mano_pickle(path)


def test_truncated_pickle_names_the_file(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps({"a": np.zeros(100)}, protocol=2)[:50])
    with pytest.raises(pickles.PickleFormatError, match="cut.pkl: corrupt or truncated"):
        pickles.load_meta_pickle(path)


def test_chumpy_expressions_evaluate_to_arrays():
    def op(module, name, **state):
        obj = pickles._CHUMPY_STAND_INS[(module, name)].__new__(pickles._CHUMPY_STAND_INS[(module, name)])
        obj.__setstate__(state)
        return obj
    x = np.arange(6.0).reshape(2, 3)
    ch = op("chumpy.ch", "Ch", x=x, _dirty_vars=set(), _itr=None)
    t = op("chumpy.reordering", "transpose", a=ch, axes=None)
    np.testing.assert_array_equal(pickles.to_numpy(t), x.T)
    s = op("chumpy.ch_ops", "add", a=ch, b=op("chumpy.ch", "Ch", x=np.ones((2, 3))))
    np.testing.assert_array_equal(pickles.to_numpy(s), x + 1)
    c = op("chumpy.reordering", "Concatenate", m0=ch, m1=s, axis=0, dterms=["m0", "m1"])
    np.testing.assert_array_equal(pickles.to_numpy(c), np.concatenate([x, x + 1]))
    sel = op("chumpy.reordering", "Select", a=ch, idxs=np.array([5, 0]))
    np.testing.assert_array_equal(pickles.to_numpy(sel), [5.0, 0.0])
    with pytest.raises(pickles.PickleFormatError, match="lacks its term 'x'"):
        pickles.to_numpy(op("chumpy.ch", "Ch", a=1))
