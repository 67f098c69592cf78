"""Build a C++ XLA FFI library for this CPU and register its targets with jax (stdlib + jax only).

Used by cpu_kernels.py for the project's kernels (cpu_conv3d.cc), and copied by the exporter into
an inference artifact (as sgf_artifact_kernels.py) so the artifact's loader, which imports nothing
from sgf_jax, can build the same kernels from the source the artifact carries.

`build(source, cache_dir, defines)` compiles `source` with the system C++ compiler (``$CXX``, else
``c++`` / ``g++`` / ``clang++``) for the host CPU (-march=native) against jaxlib's FFI headers,
caches the library in cache_dir (keyed by the source, the defines, the compiler, the jaxlib
headers and the CPU's flags; written to a temporary name and renamed, so concurrent first uses
are safe) and returns its path; it raises BuildError naming the reason where it can't. A source
that says ``#define SGF_JAX_GROUPS n`` (n groups of FFI handlers, cpu_conv3d.cc) is compiled as
one piece per CPU, up to n, side by side and linked: piece j gets ``-DSGF_JAX_PIECE=<mask>``, the
bits of its consecutive run of groups (cpu_conv3d.cc on two CPUs: 8.7 s instead of 14.3 s whole,
benchmarks/kernel_build.py).
`register(path, targets)` loads it and registers {target name: exported symbol} for XLA:CPU.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import pathlib
import re
import shutil
import subprocess
import tempfile
from concurrent.futures import ThreadPoolExecutor
from typing import Mapping

FLAGS = ("-O3", "-march=native", "-std=c++17", "-fPIC", "-shared", "-fno-math-errno", "-pthread")
_GROUPS = re.compile(r"^#define SGF_JAX_GROUPS (\d+)\s*$", re.MULTILINE)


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
          defines: Mapping[str, int | str] | None = None, cpus: int | None = None) -> pathlib.Path:
    """Compile `source` for this machine (or reuse the cached build) -> the library's path.
    cpus: compile processes at most (default: the CPUs this process may run on; 1: whole)."""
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
    text = source.read_text()
    key = hashlib.sha256("\n".join([text, version.stdout, " ".join(flags), jaxlib.__version__,
                                    str(include), cpu_flags()]).encode()).hexdigest()[:16]
    out = cache_dir / f"{source.stem}-{key}.so"
    if out.exists():
        return out
    cache_dir.mkdir(parents=True, exist_ok=True)
    masks = pieces(text, cpus)
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=cache_dir)
    os.close(fd)
    objects = [f"{tmp}.{j}.o" for j in range(len(masks))] if len(masks) > 1 else []
    base = [cxx, *flags, f"-I{include}"]
    try:
        if objects:
            def piece(j):
                return _run([*base, f"-DSGF_JAX_PIECE={masks[j]}", "-c", str(source), "-o", objects[j]],
                            f"compiling {source} (piece {j + 1} of {len(masks)})")
            with ThreadPoolExecutor(len(masks)) as pool:
                for error in pool.map(piece, range(len(masks))):
                    if error:
                        raise BuildError(error)
            error = _run([cxx, *flags, *objects, "-o", tmp], f"linking {source}'s {len(masks)} pieces")
        else:
            error = _run([*base, str(source), "-o", tmp], f"compiling {source}")
        if error:
            raise BuildError(error)
        os.replace(tmp, out)
    finally:
        for path in (tmp, *objects):
            if os.path.exists(path):
                os.unlink(path)
    return out


def pieces(text: str, cpus: int | None = None) -> list[int]:
    """The SGF_JAX_PIECE masks to compile `text` as: [] (whole) without SGF_JAX_GROUPS or with one
    CPU, else min(groups, CPUs) runs of consecutive groups, as even as they split."""
    found = _GROUPS.search(text)
    groups = int(found.group(1)) if found else 1
    if cpus is None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    n = min(groups, cpus)
    if n <= 1:
        return []
    bounds = [groups * j // n for j in range(n + 1)]
    return [sum(1 << g for g in range(bounds[j], bounds[j + 1])) for j in range(n)]


def _run(cmd: list[str], what: str) -> str | None:
    """Run one compiler command -> None, or the BuildError message naming `what` and its output's tail."""
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    except subprocess.TimeoutExpired:
        return f"{what} timed out"
    if r.returncode == 0:
        return None
    tail = "\n".join(r.stderr.strip().splitlines()[-15:])
    return f"{what} failed ({' '.join(cmd)}):\n{tail}"


def register(path: str | os.PathLike, targets: Mapping[str, str]) -> ctypes.CDLL:
    """Load the library at `path` and register each {FFI target name: symbol} for XLA:CPU."""
    import jax

    lib = ctypes.cdll.LoadLibrary(str(path))
    for name, symbol in targets.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return lib
