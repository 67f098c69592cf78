"""DexYCB S1 scores and the toolkit's results-file format."""
import numpy as np
import pytest

from sgf_jax.evaluate import dexycb


def test_scores_absolute_root_relative_procrustes():
    rng = np.random.default_rng(0)
    gt = rng.normal(scale=40.0, size=(5, 21, 3)) + [0, 0, 600]
    pred = gt + [3.0, 4.0, 0.0]  # 5 mm everywhere, rigidly shifted
    s = dexycb.dexycb_scores(gt, pred)
    assert s["absolute"]["mpjpe"] == pytest.approx(5.0)
    assert s["absolute"]["auc"] == pytest.approx(0.9, abs=0.011)  # PCK 1 from 5 of 50 mm on
    assert s["root-relative"]["mpjpe"] == pytest.approx(0.0, abs=1e-9)
    assert s["procrustes"]["mpjpe"] == pytest.approx(0.0, abs=1e-6)
    assert s["root-relative"]["auc"] == pytest.approx(1.0, abs=1e-2)  # rounding misses t = 0 only


def test_results_file_roundtrip_and_errors(tmp_path):
    joints = np.random.default_rng(1).normal(size=(3, 21, 3)) * 100
    path = tmp_path / "results.txt"
    dexycb.write_results(str(path), [7, 9, 11], joints)
    lines = path.read_text().splitlines()
    assert len(lines) == 3 and len(lines[0].split(",")) == 64 and lines[1].startswith("9,")
    back = dexycb.read_results(str(path))
    np.testing.assert_allclose(back[11], joints[2], atol=1e-4)
    path.write_text("1,2,3\n")
    with pytest.raises(ValueError, match=":1: expected 64"):
        dexycb.read_results(str(path))
