"""XLA:CPU library selection, applied when sgf_jax is imported (before JAX starts its backends).

jaxlib 0.10 sends CPU convolutions and dots to YNNPACK by default (a `ynn_fusion` in the compiled
HLO). For the voxel CNNs' stacked 2D convolutions that is the slow choice on x86: with YNNPACK
off they run on XLA's Eigen kernels, and the PoseNet fwd+bwd step at 88^3 is 1.64x faster, VoxelNet's
at 44^3 1.56x (benchmarks/xla_cpu_flags.py, figures in benchmarks/README.md). `configure_xla_cpu()` appends

    --xla_cpu_experimental_ynn_fusion_type=

(an empty list of op kinds for YNNPACK) to XLA_FLAGS. The flags are experimental, and XLA aborts the process on a flag it does not know,
so they are used only after a one-off probe (a subprocess starting JAX's CPU backend with them)
succeeded for the installed jaxlib; the answer is cached under $SGF_JAX_CACHE (default
~/.cache/sgf_jax). GPU backends ignore these CPU flags.

SGF_JAX_XLA_CPU_FLAGS=0 turns this off, =1 skips the probe. Flags the user already set in
XLA_FLAGS (the same names) are left alone; if JAX's backends are already running, nothing changes.
"""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=",)
ENV = "SGF_JAX_XLA_CPU_FLAGS"


def _flag_name(flag: str) -> str:
    return flag.split("=", 1)[0]


def _backends_started() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # pragma: no cover - private API moved: assume started, change nothing
        return True


def _jaxlib_key() -> str | None:
    try:
        from importlib import metadata
        version = metadata.version("jaxlib")
    except Exception:
        return None
    return f"jaxlib-{version}-py{sys.version_info.major}.{sys.version_info.minor}"


def cache_root() -> pathlib.Path:
    """sgf_jax's cache folder: $SGF_JAX_CACHE, else ~/.cache/sgf_jax."""
    return pathlib.Path(os.environ.get("SGF_JAX_CACHE", "~/.cache/sgf_jax")).expanduser()


def _cache_file() -> pathlib.Path:
    return cache_root() / "xla_cpu_flags.json"


def probe(flags=CPU_FLAGS, timeout: float = 120.0) -> bool:
    """True if a fresh process starts JAX's CPU backend and runs a convolution with `flags`."""
    env = dict(os.environ, XLA_FLAGS=" ".join(flags), JAX_PLATFORMS="cpu", **{ENV: "0"})
    code = ("import jax, jax.numpy as jnp; x = jnp.ones((1, 4, 4, 1)); k = jnp.ones((3, 3, 1, 1));"
            "jax.lax.conv_general_dilated(x, k, (1, 1), 'SAME', dimension_numbers=('NHWC', 'HWIO', 'NHWC'))"
            ".block_until_ready(); (jnp.ones((4, 4)) @ jnp.ones((4, 4))).block_until_ready()")
    try:
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return r.returncode == 0


def _supported() -> bool:
    key = _jaxlib_key()
    if key is None:
        return False
    path = _cache_file()
    try:
        cache = json.loads(path.read_text())
    except (OSError, ValueError):
        cache = {}
    if key not in cache:
        cache[key] = probe()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".tmp{os.getpid()}")
            tmp.write_text(json.dumps(cache, indent=1))
            os.replace(tmp, path)
        except OSError:  # a read-only home: probe again next time
            pass
    return bool(cache[key])


def configure_xla_cpu() -> list[str]:
    """Append the CPU library flags to XLA_FLAGS when that is safe; returns the flags added."""
    mode = os.environ.get(ENV, "auto").strip().lower()
    if mode in ("0", "false", "off", "no") or _backends_started():
        return []
    current = os.environ.get("XLA_FLAGS", "")
    names = {_flag_name(f) for f in current.split()}
    add = [f for f in CPU_FLAGS if _flag_name(f) not in names]
    if not add or (mode not in ("1", "true", "on", "yes") and not _supported()):
        return []
    os.environ["XLA_FLAGS"] = " ".join([current] + add).strip()
    return add
