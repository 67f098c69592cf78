"""Atomic whole-file writes (workdir JSON files)."""

import os

import pytest

from sgf_jax.io import write_text_atomic


def test_write_replaces_the_whole_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "config.json"
    write_text_atomic(path, '{"a": 1}')
    write_text_atomic(path, '{"a": 2}')
    assert path.read_text() == '{"a": 2}' and os.listdir(tmp_path) == ["config.json"]


def test_a_write_that_fails_keeps_the_old_file(tmp_path, monkeypatch):
    path = tmp_path / "val_metrics.json"
    write_text_atomic(path, "old")

    def killed(src, dst):
        raise KeyboardInterrupt  # the process stopped between the write and the rename

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        write_text_atomic(path, "new, but never finished")
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["val_metrics.json"]
