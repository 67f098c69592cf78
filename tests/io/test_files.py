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


def test_cache_lock_holds_other_processes_and_threads_until_released(tmp_path):
    """While another process holds a cache entry's lock, this process waits at `cache_lock`
    (it enters only after the holder lets go); the threads of one process take turns."""
    import subprocess
    import sys
    import threading
    import time

    from sgf_jax.io import cache_lock

    lock = tmp_path / ".register.lock"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys; from sgf_jax.io import cache_lock\n"
         f"with cache_lock({str(lock)!r}, 'the test'):\n    print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        entered = threading.Event()

        def take():
            with cache_lock(lock, "the test"):
                entered.set()
        waiter = threading.Thread(target=take)
        waiter.start()
        assert not entered.wait(0.5)  # the other process holds it
        holder.stdin.close()  # it leaves the block and exits
        assert entered.wait(30)
        waiter.join()
    finally:
        holder.kill()
        holder.wait()

    inside, most = [0], [0]

    def turn():
        with cache_lock(lock, "the test"):
            inside[0] += 1
            most[0] = max(most[0], inside[0])
            time.sleep(0.02)
            inside[0] -= 1
    threads = [threading.Thread(target=turn) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most[0] == 1


def test_cache_lock_without_file_locks_warns_and_goes_on(tmp_path, monkeypatch, caplog):
    """A filesystem without flock (some Lustre mounts: ENOLCK): the work runs unlocked, said."""
    import errno
    import fcntl

    from sgf_jax.io import cache_lock

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")
    monkeypatch.setattr(fcntl, "flock", no_locks)
    ran = []
    with caplog.at_level("WARNING", logger="sgf_jax"), cache_lock(tmp_path / ".lock", "work"):
        ran.append(1)
    assert ran == [1]
    assert "cannot lock ([Errno 37] No locks available); work is not locked" in caplog.text
