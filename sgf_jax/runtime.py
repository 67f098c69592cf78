"""Process settings for XLA:CPU, applied when sgf_jax is imported (before JAX starts its backends),
and one an entry point makes by restarting itself.

Three of them: the CPU library flags, glibc's malloc settings (opt-in), and glibc's transparent
huge pages (the train entry point). Also here, called by the train, evaluate and infer entry points:
`enable_compilation_cache(path)`, XLA's persistent compilation cache.

**XLA flags.**

jaxlib 0.10 sends CPU convolutions and dots to YNNPACK by default (a `ynn_fusion` in the compiled
HLO). For the voxel CNNs' stacked 2D convolutions that is the slow choice on x86: with YNNPACK
off they run on XLA's Eigen kernels, and the PoseNet fwd+bwd step at 88^3 is 1.64x faster, VoxelNet's
at 44^3 1.56x (benchmarks/xla_cpu_flags.py, figures in benchmarks/README.md). `configure_xla_cpu()` appends

    --xla_cpu_experimental_ynn_fusion_type=

(an empty list of op kinds for YNNPACK) to XLA_FLAGS. The flags are experimental, and XLA aborts the process on a flag it does not know,
so they are used only after a one-off probe (a subprocess starting JAX's CPU backend with them)
succeeded for the installed jaxlib; the answer is cached under $SGF_JAX_CACHE (default
~/.cache/sgf_jax). A probe that could not finish (over 2 minutes on a busy machine) decides
nothing: that process goes without the flags and the next one probes again. GPU backends ignore
these CPU flags.

SGF_JAX_XLA_CPU_FLAGS=0 turns this off, =1 skips the probe. Flags the user already set in
XLA_FLAGS (the same names) are left alone; if JAX's backends are already running, nothing changes.

**malloc (opt-in: SGF_JAX_MALLOC=1).** XLA:CPU takes each executable's temporary buffer (449 MB
for the PoseNet 88^3 train step) from malloc on every run and frees it after. glibc serves any
block above 32 MB with a fresh `mmap` and returns it with `munmap`, so the kernel zero-fills and
page-faults all of it again each step (112,000 minor faults per PoseNet step here).
`configure_malloc()` asks glibc (`mallopt`) to keep freed memory instead: one arena (only the main
arena can grow past 64 MB without `mmap`; XLA's worker threads would otherwise get arenas of
their own, which `mmap` such blocks whatever the settings), no `mmap` for large blocks, and no
trimming of the heap's top. Freed memory is then reused by the next step, as a caching allocator
would; the resident size stays at its peak. The price is the one arena: XLA's compiler threads
contend for it, and compiling took 30-50% longer here, so it pays only for long runs at large
sizes (benchmarks/malloc.py: PoseNet 88^3 step 1.03x faster, the ChebConv layer at batch 8 ~1.3x;
figures in benchmarks/README.md). Hence opt-in.

It is glibc-only (elsewhere it does nothing), must run before the first computation (the thread
pool's arenas are created at its threads' first malloc; sgf_jax does it at import when
SGF_JAX_MALLOC=1), and leaves alone any `MALLOC_*` variable the user set (glibc read those at
start).

**Transparent huge pages (the train and evaluate entry points; SGF_JAX_THP=0 turns it off).** The other way to
cut those page faults: glibc >= 2.35 asks the kernel for 2 MiB pages on the memory it maps when
started with GLIBC_TUNABLES=glibc.malloc.hugetlb=1 (madvise(MADV_HUGEPAGE); Linux's
transparent_hugepage mode 'madvise' or 'always'), so each fault maps 512 times more memory; the
arenas stay as they are, so compiles do not slow down. A tunable is read only when a process
starts, so `python -m sgf_jax.train` restarts itself with it at once (`reexec_with_thp()`:
os.execve, same pid and arguments; not when the variable names the tunable already, not when
JAX's backends run). The PoseNet 88^3 train step: 1.10x faster, 115,600 -> ~570 page faults per
step, compile time unchanged (benchmarks/malloc.py --setting thp: alternating processes; figures
in benchmarks/README.md). PyTorch in the same processes did not gain (0.91x there). The paper
config's forward (what evaluate runs per batch): 1.04-1.06x (session 16). infer does not restart:
the restart (~0.1 s) would cost about what it saves on one paper-size frame (~60 ms).
On a virtual machine that reports free memory to its host (a virtio balloon with free page
reporting, at 2 MiB blocks), the huge pages a step freed go back to the host when the process
pauses for a second or more, and the next step faults them in at a higher cost: PoseNet 88^3 1.58x
slower after a 2 s pause, 4 KiB pages not affected (benchmarks/idle_gap.py). Steps back to back do
not pay it; a process serving frames with pauses between them on such a machine can keep its
memory with SGF_JAX_MALLOC=1.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import json
import logging
import os
import pathlib
import subprocess
import sys

CPU_FLAGS = ("--xla_cpu_experimental_ynn_fusion_type=",)
ENV = "SGF_JAX_XLA_CPU_FLAGS"
_OFF = ("0", "false", "off", "no")  # what an SGF_JAX_* switch takes for off


def setup_logging(level: int = logging.INFO, stream=None, force: bool = True) -> None:
    """Our log lines ("HH:MM:SS message") on ``stream`` (default stdout); absl / orbax / jax /
    grain chatter only from WARNING up, and a checkpoint write that found no room told without
    its background noise (quiet_failed_write_noise). ``force=False`` leaves a root logger that
    already has handlers alone (a host program's or pytest's)."""
    logging.basicConfig(level=level, format="%(asctime)s %(message)s", datefmt="%H:%M:%S",
                        stream=stream or sys.stdout, force=force)
    for name in ("absl", "orbax", "jax", "grain"):
        logging.getLogger(name).setLevel(logging.WARNING)
    quiet_failed_write_noise()


class _NoTracebackWhenDiskFull(logging.Filter):
    """orbax's background writer threads log each write that failed with its traceback (some 40
    lines a thread). Where the failure is a full disk, quota or file-size limit, the message says
    it all (and CheckpointWriteError says it again in one line): the record keeps its message and
    loses the traceback. Any other failure keeps its traceback."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info:
            from sgf_jax.io.files import disk_full_reason
            if disk_full_reason(record.getMessage()):
                record.exc_info, record.exc_text = None, None
        return True


_FILTER = _NoTracebackWhenDiskFull()


def _closed_loop_callback(unraisable) -> bool:
    """An unraisable RuntimeError('Event loop is closed') raised by asyncio's call_soon_threadsafe:
    tensorstore completing a write's future after orbax closed the event loop that awaited it,
    once per pending write when a checkpoint save fails (~190 tracebacks for a 3 MB state)."""
    exc = unraisable.exc_value
    if not (isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed"):
        return False
    tb = unraisable.exc_traceback
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    return tb is not None and tb.tb_frame.f_code.co_filename.endswith(os.path.join("asyncio", "base_events.py"))


def quiet_failed_write_noise() -> None:
    """Keep what a failed checkpoint write prints to its cause: _NoTracebackWhenDiskFull on the
    absl logger (orbax logs through it), and a sys.unraisablehook that drops the closed-loop
    callbacks (_closed_loop_callback) and hands every other unraisable exception to the hook
    it replaces. Idempotent."""
    absl = logging.getLogger("absl")
    if _FILTER not in absl.filters:
        absl.addFilter(_FILTER)
    previous = sys.unraisablehook
    if getattr(previous, "_sgf_jax", False):
        return

    def hook(unraisable):
        if not _closed_loop_callback(unraisable):
            previous(unraisable)

    hook._sgf_jax = True
    sys.unraisablehook = hook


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


DEFAULT_COMPILATION_CACHE = "default"  # = cache_root() / "xla"


def compilation_cache_dir(path: str | os.PathLike) -> pathlib.Path | None:
    """The folder `path` names for XLA's persistent compilation cache: 'default' is
    $SGF_JAX_CACHE/xla (~/.cache/sgf_jax/xla when that is unset, as every sgf_jax cache), '' is
    none (off), anything else a folder ('~' expanded; './default' for a folder of that name)."""
    if not str(path):
        return None
    if str(path) == DEFAULT_COMPILATION_CACHE:
        return cache_root() / "xla"
    return pathlib.Path(path).expanduser()


def enable_compilation_cache(path: str | os.PathLike) -> None:
    """XLA's persistent compilation cache in `path` (compilation_cache_dir: 'default', '' = leave it
    off, or a folder): a resumed or repeated run, evaluation or inference skips the compiles of
    programs that took 2 s or more (the train and evaluate entry points:
    config.train.compilation_cache; infer: --compilation-cache)."""
    directory = compilation_cache_dir(path)
    if directory is None:
        return
    import jax

    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def _cache_file() -> pathlib.Path:
    return cache_root() / "xla_cpu_flags.json"


def probe(flags=CPU_FLAGS, timeout: float = 120.0) -> bool | None:
    """True if a fresh process starts JAX's CPU backend and runs a convolution with `flags`, False
    if it fails, None if that could not be found out: the process did not finish within `timeout`
    seconds (a busy machine) or could not be started."""
    env = dict(os.environ, XLA_FLAGS=" ".join(flags), JAX_PLATFORMS="cpu", **{ENV: "0"})
    code = ("import jax, jax.numpy as jnp; x = jnp.ones((1, 4, 4, 1)); k = jnp.ones((3, 3, 1, 1));"
            "jax.lax.conv_general_dilated(x, k, (1, 1), 'SAME', dimension_numbers=('NHWC', 'HWIO', 'NHWC'))"
            ".block_until_ready(); (jnp.ones((4, 4)) @ jnp.ones((4, 4))).block_until_ready()")
    try:
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired):
        return None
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
        answer = probe()
        if answer is None:  # undecided (a probe slower than its timeout): not cached, asked again next time
            return False
        cache[key] = answer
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
    if mode in _OFF or _backends_started():
        return []
    current = os.environ.get("XLA_FLAGS", "")
    names = {_flag_name(f) for f in current.split()}
    add = [f for f in CPU_FLAGS if _flag_name(f) not in names]
    if not add or (mode not in ("1", "true", "on", "yes") and not _supported()):
        return []
    os.environ["XLA_FLAGS"] = " ".join([current] + add).strip()
    return add


# glibc <malloc.h> parameter numbers for mallopt().
M_TRIM_THRESHOLD, M_MMAP_MAX, M_ARENA_MAX = -1, -4, -8
MALLOC_ENV = "SGF_JAX_MALLOC"
# Set through mallopt: (parameter, value, the environment variable glibc reads for it at start).
MALLOC_SETTINGS = (
    (M_ARENA_MAX, 1, "MALLOC_ARENA_MAX"),
    (M_MMAP_MAX, 0, "MALLOC_MMAP_MAX_"),
    (M_TRIM_THRESHOLD, 2**31 - 1, "MALLOC_TRIM_THRESHOLD_"),  # an int: trim only above 2 GiB free
)
_malloc_configured: list[str] | None = None


def _libc():
    """The process's glibc as a ctypes library, or None (musl, macOS, Windows, static builds)."""
    if not sys.platform.startswith("linux"):
        return None
    import platform
    if platform.libc_ver()[0] != "glibc":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        libc.mallopt.restype = ctypes.c_int
    except (OSError, AttributeError):
        return None
    return libc


THP_ENV = "SGF_JAX_THP"
THP_TUNABLE = "glibc.malloc.hugetlb"


def without_thp_tunable(tunables: str) -> str:
    """GLIBC_TUNABLES without its glibc.malloc.hugetlb entry."""
    return ":".join(t for t in tunables.split(":") if t and not t.startswith(THP_TUNABLE + "="))


def _thp_supported() -> bool:
    """Linux with glibc >= 2.35 (the hugetlb tunable) and transparent huge pages not 'never'."""
    if not sys.platform.startswith("linux"):
        return False
    import platform
    name, version = platform.libc_ver()
    try:
        if name != "glibc" or tuple(int(v) for v in version.split(".")[:2]) < (2, 35):
            return False
        mode = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
    except (OSError, ValueError):
        return False
    return "[always]" in mode or "[madvise]" in mode


def thp_environment(env=None) -> dict:
    """The environment entries that start a process with glibc's transparent-huge-page tunable
    ({} where unsupported, or SGF_JAX_THP=0)."""
    env = os.environ if env is None else env
    if env.get(THP_ENV, "1").strip().lower() in _OFF or not _thp_supported():
        return {}
    rest = without_thp_tunable(env.get("GLIBC_TUNABLES", ""))
    return {"GLIBC_TUNABLES": ":".join(t for t in (rest, THP_TUNABLE + "=1") if t)}


def reexec_with_thp() -> None:
    """Restart this process (same pid, interpreter and arguments) with glibc's transparent-huge-page
    tunable, where it is supported and not named in GLIBC_TUNABLES yet (module docstring). Call it
    first thing in an entry point; returns where it does nothing."""
    if THP_TUNABLE in os.environ.get("GLIBC_TUNABLES", "") or _backends_started():
        return
    extra = thp_environment()
    if not extra:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        os.execve(sys.executable, [sys.executable] + sys.orig_argv[1:], {**os.environ, **extra})
    except OSError:  # no exec here (sandbox): carry on without
        return


def configure_malloc() -> list[str]:
    """Keep freed memory in the process (glibc mallopt, above); returns the settings made.

    Runs once per process; does nothing unless SGF_JAX_MALLOC=1 (opt-in: module docstring), off
    glibc, or once JAX's backends run (their threads may already own arenas). A `MALLOC_*`
    variable in the environment wins.
    """
    global _malloc_configured
    if _malloc_configured is not None:
        return list(_malloc_configured)
    done: list[str] = []
    mode = os.environ.get(MALLOC_ENV, "0").strip().lower()
    libc = _libc() if mode in ("1", "true", "on", "yes") and not _backends_started() else None
    if libc is not None:
        for param, value, env in MALLOC_SETTINGS:
            if env in os.environ:
                continue
            if libc.mallopt(param, value) == 1:
                done.append(f"{env}={value}")
    _malloc_configured = done
    return list(done)
