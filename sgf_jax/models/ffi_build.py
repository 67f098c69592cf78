"""Build a C++ XLA FFI library for this CPU and register its targets with jax (stdlib + jax only).

Used by cpu_kernels.py for the project's kernels (cpu_conv3d.cc), and copied by the exporter into
an inference artifact (as sgf_artifact_kernels.py) so the artifact's loader, which imports nothing
from sgf_jax, can build the same kernels from the source the artifact carries.

`build(source, cache_dir, defines)` compiles `source` with the system C++ compiler (``$CXX``, else
``c++`` / ``g++`` / ``clang++``) for the host CPU (-march=native) against jaxlib's FFI headers,
caches the library in cache_dir (keyed by the source, the defines, the compiler, the jaxlib
headers and the CPU's flags; written to a temporary name and renamed, so concurrent first uses
are safe) and returns its path; it raises BuildError naming the reason where it can't.
`register(path, targets)` loads it and registers {target name: exported symbol} for XLA:CPU.
"""
from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import pathlib
import shutil
import subprocess
import tempfile
import time
from typing import Mapping

log = logging.getLogger(__name__)

FLAGS = ("-O3", "-march=native", "-std=c++17", "-fPIC", "-shared", "-fno-math-errno", "-pthread")


class BuildError(RuntimeError):
    """The library could not be built (no compiler, a failed or timed-out compile)."""


def compiler() -> str | None:
    """The C++ compiler to use: $CXX, else the first of c++, g++, clang++ on PATH."""
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def cpu_flags() -> str:
    """The CPU's feature line (part of the cache key: -march=native builds for this CPU only)."""
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    import platform
    return platform.processor() or platform.machine()


def build(source: str | os.PathLike, cache_dir: str | os.PathLike,
          defines: Mapping[str, int | str] | None = None) -> pathlib.Path:
    """Compile `source` for this machine (or reuse the cached build) -> the library's path."""
    import jax
    import jaxlib

    source, cache_dir = pathlib.Path(source), pathlib.Path(cache_dir)
    cxx = compiler()
    if cxx is None:
        raise BuildError("no C++ compiler found (set $CXX, or install g++)")
    include = jax.ffi.include_dir()
    flags = list(FLAGS) + [f"-D{k}={v}" for k, v in sorted((defines or {}).items())]
    try:
        version = subprocess.run([cxx, "--version"], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise BuildError(f"{cxx} --version failed: {e}") from e
    if version.returncode != 0:
        raise BuildError(f"{cxx} --version failed (exit {version.returncode}): {version.stderr.strip()[-300:]}")
    key = hashlib.sha256("\n".join([source.read_text(), version.stdout, " ".join(flags), jaxlib.__version__,
                                    str(include), cpu_flags()]).encode()).hexdigest()[:16]
    out = cache_dir / f"{source.stem}-{key}.so"
    if out.exists():
        return out
    cache_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=cache_dir)
    os.close(fd)
    cmd = [cxx, *flags, f"-I{include}", str(source), "-o", tmp]
    log.info("compiling %s for this CPU with %s (once: kept in %s; a minute or so)", source.name,
             cxx, cache_dir)  # else a silent pause before the first step
    start = time.perf_counter()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if r.returncode != 0:
            tail = "\n".join(r.stderr.strip().splitlines()[-15:])
            raise BuildError(f"compiling {source} failed ({' '.join(cmd)}):\n{tail}")
        os.replace(tmp, out)
        log.info("compiled %s in %.0f s", out.name, time.perf_counter() - start)
    except subprocess.TimeoutExpired as e:
        raise BuildError(f"compiling {source} timed out") from e
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def register(path: str | os.PathLike, targets: Mapping[str, str]) -> ctypes.CDLL:
    """Load the library at `path` and register each {FFI target name: symbol} for XLA:CPU."""
    import jax

    lib = ctypes.cdll.LoadLibrary(str(path))
    for name, symbol in targets.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return lib
