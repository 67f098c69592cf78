"""sgf_jax.runtime: the XLA:CPU flag is added only when safe, once, and can be turned off; the opt-in
malloc settings keep large buffers mapped."""
import json
import os
import platform
import subprocess
import sys

import pytest

from sgf_jax import runtime

SHOW = "import os, sgf_jax; print(os.environ.get('XLA_FLAGS', ''))"


def _flags_after_import(tmp_path, **env):
    e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", runtime.ENV)}
    e.update(SGF_JAX_CACHE=str(tmp_path), **env)
    out = subprocess.run([sys.executable, "-c", SHOW], env=e, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_flag_added_after_a_cached_probe(tmp_path):
    flags = _flags_after_import(tmp_path)  # probes this jaxlib
    cache = json.loads((tmp_path / "xla_cpu_flags.json").read_text())
    assert len(cache) == 1
    if list(cache.values())[0]:
        assert flags == " ".join(runtime.CPU_FLAGS)
    else:  # XLA:CPU's YNNPACK fusions, and the flag, came after jaxlib 0.6; 0.10 has them
        import jaxlib
        assert tuple(map(int, jaxlib.__version__.split(".")[:2])) < (0, 10), jaxlib.__version__
        assert flags == ""
    # a cached "unsupported" answer is obeyed: nothing is added, no probe runs
    (tmp_path / "xla_cpu_flags.json").write_text(json.dumps({k: False for k in cache}))
    assert _flags_after_import(tmp_path) == ""


def test_off_switch_and_user_flags_left_alone(tmp_path):
    assert _flags_after_import(tmp_path, **{runtime.ENV: "0"}) == ""
    mine = "--xla_cpu_experimental_ynn_fusion_type=dot --xla_force_host_platform_device_count=2"
    assert _flags_after_import(tmp_path, XLA_FLAGS=mine, **{runtime.ENV: "1"}) == mine


def test_probe_rejects_an_unknown_flag():
    assert runtime.probe(("--xla_this_flag_does_not_exist=1",), timeout=120) is False


def test_a_probe_that_did_not_finish_decides_nothing(tmp_path, monkeypatch):
    """A probe over its timeout (a busy machine) is no answer: this process goes without the
    flags, nothing is cached, and the next process probes again (it used to cache 'unsupported'
    for good: the CPU flags off for that jaxlib on that home ever after)."""
    monkeypatch.setenv("SGF_JAX_CACHE", str(tmp_path))

    def slow(*args, **kwargs):
        raise subprocess.TimeoutExpired(args[0], kwargs.get("timeout"))

    monkeypatch.setattr(runtime.subprocess, "run", slow)
    assert runtime.probe() is None
    assert runtime._supported() is False
    assert not (tmp_path / "xla_cpu_flags.json").exists()
    monkeypatch.setattr(runtime, "probe", lambda: True)  # the next try finishes
    assert runtime._supported() is True
    assert json.loads((tmp_path / "xla_cpu_flags.json").read_text()) == {runtime._jaxlib_key(): True}


# the fewest minor page faults of one call making a 64 MiB output -> `faults`
MEASURE = """
import resource, jax, jax.numpy as jnp
f = jax.jit(lambda x: x * 2.0 + 1.0)
x = jnp.ones((64, 2**18), jnp.float32)  # 64 MiB in and out: above glibc's largest mmap threshold
for _ in range(12):  # the heap grows to its working size over the first calls
    f(x).block_until_ready()
faults = []
for _ in range(6):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    f(x).block_until_ready()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
faults = min(faults)
"""

FAULTS = """
import sgf_jax
from sgf_jax import runtime
""" + MEASURE + """
print(runtime.configure_malloc(), faults)
"""


def _faults_per_call(**env):  # the fewest minor page faults of one call
    e = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != runtime.MALLOC_ENV}
    e.update(env)
    out = subprocess.run([sys.executable, "-c", FAULTS], env=e, capture_output=True, text=True, check=True)
    settings, faults = out.stdout.strip().rsplit(" ", 1)
    return settings, int(faults)


def test_malloc_keeps_large_buffers_mapped():
    """With the settings (SGF_JAX_MALLOC=1) each call's 64 MiB output reuses freed memory; without
    (the default: glibc's own) every call maps and page-faults it afresh."""
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        pytest.skip("the malloc settings are glibc's")
    on, faults_on = _faults_per_call(**{runtime.MALLOC_ENV: "1"})
    off, faults_off = _faults_per_call()
    assert "MALLOC_ARENA_MAX=1" in on and "MALLOC_MMAP_MAX_=0" in on and off == "[]"
    assert faults_off > 10_000 > 1_000 > faults_on  # 64 MiB = 16,384 pages of 4 KiB
    # a variable the user set is left to glibc (read at start), the others still made
    mine, _ = _faults_per_call(MALLOC_ARENA_MAX="4", **{runtime.MALLOC_ENV: "1"})
    assert "MALLOC_ARENA_MAX" not in mine and "MALLOC_MMAP_MAX_=0" in mine


THP = """
import os, sys
print("start", os.getpid(), flush=True)
from sgf_jax import runtime
runtime.reexec_with_thp()
""" + MEASURE + """
print("result", os.environ.get("GLIBC_TUNABLES", ""), faults, sys.argv[1:], sep="|")
"""


def test_entry_point_restarts_itself_with_transparent_huge_pages(tmp_path):
    """reexec_with_thp (python -m sgf_jax.train calls it): the same process (pid) restarts with
    glibc's hugetlb tunable and its arguments, once; the 64 MiB output then faults in 2 MiB pages
    (a machine without free huge pages would fall back to 4 KiB ones); SGF_JAX_THP=0 keeps glibc's
    defaults."""
    if not runtime._thp_supported():
        pytest.skip("needs Linux transparent huge pages and glibc >= 2.35")
    script = tmp_path / "entry.py"
    script.write_text(THP)

    def run(**env):
        e = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", runtime.THP_ENV)}
        e.update(env)
        out = subprocess.run([sys.executable, str(script), "--flag", "x"], env=e, capture_output=True, text=True,
                             check=True).stdout.split("\n")
        starts = [ln for ln in out if ln.startswith("start")]
        _, tunables, faults, args = [ln for ln in out if ln.startswith("result|")][0].split("|")
        return starts, tunables, int(faults), args

    starts, tunables, faults_on, args = run()
    assert len(starts) == 2 and starts[0] == starts[1]  # exec'd once, same pid
    assert tunables == "glibc.malloc.hugetlb=1" and args == "['--flag', 'x']"
    starts, tunables, faults_off, _ = run(**{runtime.THP_ENV: "0"})
    assert len(starts) == 1 and tunables == ""
    assert faults_off > 10_000 > 4_000 > faults_on  # 16,384 pages of 4 KiB; 32 of 2 MiB


def test_compilation_cache_default_follows_sgf_jax_cache(tmp_path, monkeypatch):
    """'default' (the train config's and infer's) is $SGF_JAX_CACHE/xla like every sgf_jax cache,
    ~/.cache/sgf_jax/xla without it; '' is off; a path is that folder."""
    from sgf_jax import config as config_lib
    assert config_lib.load_config("configs/synth.py").train.compilation_cache == runtime.DEFAULT_COMPILATION_CACHE
    monkeypatch.setenv("SGF_JAX_CACHE", str(tmp_path / "c"))
    assert runtime.compilation_cache_dir("default") == tmp_path / "c" / "xla"
    monkeypatch.delenv("SGF_JAX_CACHE")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert runtime.compilation_cache_dir("default") == tmp_path / "home" / ".cache" / "sgf_jax" / "xla"
    assert runtime.compilation_cache_dir("") is None
    assert runtime.compilation_cache_dir("~/x") == tmp_path / "home" / "x"
    assert runtime.compilation_cache_dir("./default") == runtime.pathlib.Path("default")


def test_a_failed_write_keeps_its_cause_and_drops_the_background_noise(monkeypatch):
    """quiet_failed_write_noise: an absl record of a full disk loses its traceback (its message
    stays), any other keeps it; an unraisable 'Event loop is closed' from asyncio (as tensorstore's
    late callbacks raise it; here from a __del__, a real unraisable) is dropped, any other
    unraisable reaches the hook that was there before."""
    import asyncio
    import gc
    import logging

    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(type(u.exc_value).__name__))
    runtime.quiet_failed_write_noise()
    runtime.quiet_failed_write_noise()  # idempotent: one filter, one hook
    absl = logging.getLogger("absl")
    assert sum(isinstance(f, runtime._NoTracebackWhenDiskFull) for f in absl.filters) == 1

    def record(message):
        try:
            raise ValueError(message)
        except ValueError:
            r = logging.LogRecord("absl", logging.ERROR, __file__, 1, "%s", (message,), sys.exc_info())
        absl.filters[0].filter(r)
        return r

    assert record("RESOURCE_EXHAUSTED: Failed writing ...: No space left on device").exc_info is None
    assert record("Failed writing: File too large").exc_info is None
    assert record("a bug in a writer thread").exc_info is not None

    loop = asyncio.new_event_loop()
    loop.close()

    class LateCallback:
        def __init__(self, error=None):
            self.error = error

        def __del__(self):
            if self.error:
                raise self.error
            loop.call_soon_threadsafe(print)  # RuntimeError: Event loop is closed

    LateCallback()
    gc.collect()
    assert seen == []
    LateCallback(ValueError("something else"))
    gc.collect()
    assert seen == ["ValueError"]
