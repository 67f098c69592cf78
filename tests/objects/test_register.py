"""`python -m sgf_jax.objects.register`: meshes in, one .npz of icosphere approximations out; bad
meshes, flags and output paths named in one line before the registration runs."""
import numpy as np
import pytest
import trimesh

from sgf_jax.objects import approximation, register


def test_registers_a_box_into_one_npz(tmp_path, capsys):
    trimesh.creation.box((0.05, 0.06, 0.07)).export(tmp_path / "box.obj")  # metres, as YCB's
    out = tmp_path / "lib" / "objects.npz"
    assert register.main(["--meshes", str(tmp_path / "box.obj"), "--out", str(out), "--level", "1",
                          "--iters", "3", "--samples", "200", "--units", "m", "--no-png"]) == 0
    z = np.load(out)
    assert list(z["names"]) == ["box"] and z["verts"].shape == (1, 42, 3) and z["faces"].shape == (80, 3)
    assert int(z["level"]) == 1 and int(z["iters"]) == 3
    assert 0 < float(z["chamfer_mm"][0]) < 50  # mm: the box spans 50-70 mm
    assert "wrote" in capsys.readouterr().out


def test_bad_meshes_flags_and_outputs_are_named_before_registering(tmp_path, capsys, monkeypatch):
    def registered(*_, **__):
        raise AssertionError("registered before the input was checked")
    monkeypatch.setattr(approximation, "register", registered)
    trimesh.creation.box((5.0, 6.0, 7.0)).export(tmp_path / "box.obj")
    (tmp_path / "broken.obj").write_text("v 1 2\nf 1 2 3 4\n")
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    box, out = str(tmp_path / "box.obj"), str(tmp_path / "r.npz")
    none, broken, under_a_file = tmp_path / "none.obj", tmp_path / "broken.obj", a_file / "r.npz"
    for argv, message in [
            (["--meshes", str(none), "--out", out], f"--meshes: {none} does not exist"),
            (["--meshes", str(broken), "--out", out], f"mesh {broken}: cannot be read"),
            (["--meshes", box, "--out", str(under_a_file)],
             f"--out {under_a_file}: {a_file} is a file, not a folder")]:
        assert register.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"error: {message}") and len(err.strip().splitlines()) == 1, err
    for flag in ("--iters", "--samples"):
        with pytest.raises(SystemExit) as exit_:
            register.main(["--meshes", box, "--out", out, flag, "0"])
        assert exit_.value.code == 2
        assert f"argument {flag}: expected an integer >= 1, got 0" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "box.obj", "broken.obj"]
