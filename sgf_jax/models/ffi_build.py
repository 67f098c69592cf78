"""Build a C++ XLA FFI library for this CPU and register its targets with jax (stdlib + jax only).

Used by cpu_kernels.py for the project's kernels (cpu_conv3d.cc), and copied by the exporter into
an inference artifact (as sgf_artifact_kernels.py) so the artifact's loader, which imports nothing
from sgf_jax, can build the same kernels from the source the artifact carries.

`build(source, cache_dir, defines)` compiles `source` with the system C++ compiler (``$CXX``, else
``c++`` / ``g++`` / ``clang++``) for the host CPU (-march=native) against jaxlib's FFI headers,
caches the library in cache_dir (keyed by the source, the defines, the compiler, the jaxlib
headers and the CPU's flags; written to a temporary name and renamed, so no process loads a
half-written library; one process builds while the others that need the same library, the ranks
of a node or pytest's workers, wait for it under a lock file beside it) and returns its path; it
raises BuildError naming the reason where it can't.
`register(path, targets)` loads it and registers {target name: exported symbol} for XLA:CPU.
"""
from __future__ import annotations

import contextlib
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


def usable_cpus() -> int:
    """The cores this process may run on (its affinity mask: a SLURM task's share), else all."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def build(source: str | os.PathLike, cache_dir: str | os.PathLike,
          defines: Mapping[str, int | str] | None = None, parts: int = 1) -> pathlib.Path:
    """Compile `source` for this machine (or reuse the cached build) -> the library's path.

    ``parts`` > 1, for a source that splits itself by FFI_BUILD_PART / FFI_BUILD_PARTS (see
    cpu_conv3d.cc): that many compiles of it at once, each to an object file, then one link; the
    same library (and cache key) as one compile, in a fraction of the time on several cores."""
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
    with _lock(cache_dir / f"{out.name}.lock", out.name):
        if out.exists():  # built by the process this one waited for
            return out
        return _compile(cxx, flags, include, source, out, parts)


@contextlib.contextmanager
def _lock(path: pathlib.Path, name: str):
    """Hold the lock file `path` while `name` is built: other threads and processes building the
    same library wait (a few compiler runs each otherwise, on the same cores, for one result).
    Released by the kernel if the holder dies. Where the folder or filesystem has no locks, the
    build goes on unlocked (the rename keeps it safe; the cost is repeated work). The same flock
    as sgf_jax.io.files.cache_lock, written again here: this module is copied into artifacts,
    whose loader imports nothing from sgf_jax."""
    fd = None
    try:
        try:
            import fcntl
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                log.info("waiting for another process compiling %s (lock %s)", name, path)
                fcntl.flock(fd, fcntl.LOCK_EX)
        except (ImportError, OSError) as e:  # no fcntl (not POSIX), a read-only folder, ENOLCK
            log.info("building %s without a lock (%s: %s)", name, path, e)
        yield
    finally:
        if fd is not None:
            os.close(fd)  # releases the lock (also when the wait was interrupted)


def _compile(cxx: str, flags: list[str], include: str, source: pathlib.Path, out: pathlib.Path,
             parts: int) -> pathlib.Path:
    cache_dir = out.parent
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=cache_dir)
    os.close(fd)
    log.info("compiling %s for this CPU with %s%s (once: kept in %s; a minute or so)", source.name,
             cxx, f" in {parts} parts at once" if parts > 1 else "", cache_dir)  # not a silent pause
    start = time.perf_counter()
    objects = [f"{tmp}.{i}.o" for i in range(parts)] if parts > 1 else []
    try:
        if parts > 1:  # the parts' objects at once, then one link
            compile_flags = [f for f in flags if f != "-shared"] + ["-c"]
            _run_all([[cxx, *compile_flags, f"-DFFI_BUILD_PART={i}", f"-DFFI_BUILD_PARTS={parts}",
                       f"-I{include}", str(source), "-o", obj] for i, obj in enumerate(objects)], source)
            _run_all([[cxx, "-shared", "-fPIC", "-pthread", *objects, "-o", tmp]], source)
        else:
            _run_all([[cxx, *flags, f"-I{include}", str(source), "-o", tmp]], source)
        os.replace(tmp, out)
        log.info("compiled %s in %.0f s", out.name, time.perf_counter() - start)
    finally:
        for path in [tmp, *objects]:
            if os.path.exists(path):
                os.unlink(path)
    return out


def _run_all(cmds: list[list[str]], source: pathlib.Path, timeout: float = 600) -> None:
    """Run the compiler commands side by side; BuildError with the first failure's last lines."""
    procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for cmd in cmds]
    deadline = time.monotonic() + timeout
    failed = None
    try:
        for cmd, proc in zip(cmds, procs):
            try:
                _, err = proc.communicate(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired as e:
                raise BuildError(f"compiling {source} timed out") from e
            if proc.returncode != 0 and failed is None:
                failed = (cmd, err)
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    if failed is not None:
        tail = "\n".join(failed[1].strip().splitlines()[-15:])
        raise BuildError(f"compiling {source} failed ({' '.join(failed[0])}):\n{tail}")


def register(path: str | os.PathLike, targets: Mapping[str, str]) -> ctypes.CDLL:
    """Load the library at `path` and register each {FFI target name: symbol} for XLA:CPU."""
    import jax

    lib = ctypes.cdll.LoadLibrary(str(path))
    for name, symbol in targets.items():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return lib
