"""Atomic whole-file writes (workdir JSON files, pictures, meshes, exported files)."""

import errno
import os
import subprocess
import sys

import pytest

from sgf_jax.io import atomic_write, is_disk_full, savefig_atomic, write_text_atomic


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


def test_a_write_the_disk_refuses_names_the_file_and_keeps_the_old_one(tmp_path):
    """A real EFBIG (RLIMIT_FSIZE in a child process; a full disk's ENOSPC takes the same way):
    the OSError names the file being written, not the temporary nor none (write() errors carry
    no name), the old file is as it was and no temporary is left."""
    path = tmp_path / "eval_val.json"
    path.write_text("old")
    child = ("import errno, resource, signal, sys\n"
             "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
             "resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))\n"
             "from sgf_jax.io import is_disk_full, write_text_atomic\n"
             "try:\n"
             f"    write_text_atomic({str(path)!r}, 'x' * 100_000)\n"
             "except OSError as e:\n"
             "    print(e.errno == errno.EFBIG, is_disk_full(e), e.filename, sep='|')\n")
    r = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == f"True|True|{path}", r.stderr[-2000:]
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["eval_val.json"]


def test_an_error_inside_the_block_keeps_the_old_file_and_its_own_name(tmp_path):
    path = tmp_path / "hand.ply"
    path.write_bytes(b"old")
    with pytest.raises(OSError) as info:
        with atomic_write(path, "wb") as f:
            f.write(b"partial")
            raise OSError(errno.ENOSPC, "No space left on device")  # as f.write raises it
    assert info.value.filename == str(path) and is_disk_full(info.value)
    with pytest.raises(FileNotFoundError) as info:  # another file's error is left as it is
        with atomic_write(path, "wb") as f:
            open(tmp_path / "missing.bin", "rb")
    assert info.value.filename == str(tmp_path / "missing.bin")
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["hand.ply"]
    assert not is_disk_full(info.value) and not is_disk_full(ValueError("no"))


def test_savefig_atomic_closes_the_figure_when_the_write_fails(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    savefig_atomic(plt.figure(), tmp_path / "ok.png", dpi=20)
    assert (tmp_path / "ok.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "taken.png").mkdir()  # a real OSError on the rename
    fig = plt.figure()
    with pytest.raises(IsADirectoryError) as info:
        savefig_atomic(fig, tmp_path / "taken.png", dpi=20)
    assert info.value.filename == str(tmp_path / "taken.png")
    assert fig.number not in plt.get_fignums() and sorted(os.listdir(tmp_path)) == ["ok.png", "taken.png"]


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
