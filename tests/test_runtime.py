"""sgf_jax.runtime: the XLA:CPU flag is added only when safe, once, and can be turned off."""
import json
import os
import subprocess
import sys

from sgf_jax import runtime

SHOW = "import os, sgf_jax; print(os.environ.get('XLA_FLAGS', ''))"


def _flags_after_import(tmp_path, **env):
    e = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", runtime.ENV)}
    e.update(SGF_JAX_CACHE=str(tmp_path), **env)
    out = subprocess.run([sys.executable, "-c", SHOW], env=e, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_flag_added_after_a_cached_probe(tmp_path):
    assert _flags_after_import(tmp_path) == " ".join(runtime.CPU_FLAGS)  # probes this jaxlib
    cache = json.loads((tmp_path / "xla_cpu_flags.json").read_text())
    assert list(cache.values()) == [True]
    # a cached "unsupported" answer is obeyed: nothing is added, no probe runs
    (tmp_path / "xla_cpu_flags.json").write_text(json.dumps({k: False for k in cache}))
    assert _flags_after_import(tmp_path) == ""


def test_off_switch_and_user_flags_left_alone(tmp_path):
    assert _flags_after_import(tmp_path, **{runtime.ENV: "0"}) == ""
    mine = "--xla_cpu_experimental_ynn_fusion_type=dot --xla_force_host_platform_device_count=2"
    assert _flags_after_import(tmp_path, XLA_FLAGS=mine, **{runtime.ENV: "1"}) == mine


def test_probe_rejects_an_unknown_flag():
    assert not runtime.probe(("--xla_this_flag_does_not_exist=1",), timeout=120)
