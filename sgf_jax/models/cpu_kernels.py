"""The project's C++ kernels for XLA:CPU (cpu_conv3d.cc), built on first use.

XLA:CPU runs the voxel CNNs' convolutions (as stacked 2D convolutions, conv3d.py) at about half
the rate this kind of CPU allows, their kernel gradients slower still, and BatchNorm's per-channel
sums of fused products (x * x, g * (x - mean)) at a few GB/s. cpu_conv3d.cc holds two
register-blocked direct kernels, the stride-1 convolution of a padded channel-last input and its
kernel gradient, which conv3d.py's 'direct' lowering calls through the XLA FFI (jax.ffi), two
one-pass per-channel statistics kernels that norm.py's BatchNorm and bias use, and the GraFormers'
Chebyshev graph convolution (the whole layer with its projections, its basis T_k(L) X and its
Clenshaw sum, graph_ops.py): XLA:CPU's gathers and scatters run those propagations at a fraction
of the memory speed, and the (B, N, (K + 1) F) basis between them and the projection costs a
write and a read of its own. Last, the GraFormers' self-attention with its dropout, forward and
backward, fused (attention_ops.py): XLA writes and reads the (B, h, N, N) scores and
probabilities several times per step.

`load()` compiles the source once per machine with the system C++ compiler (``$CXX``, else ``c++``
/ ``g++``) for the host CPU (-march=native), caches the library under $SGF_JAX_CACHE (default
~/.cache/sgf_jax; keyed by the source, the compiler, the jaxlib headers and the CPU's flags;
written to a temporary name and renamed, so concurrent first uses are safe) and registers the FFI
targets. Without a compiler, or if the build fails, it warns once, naming the reason, and returns
None: conv3d.py then runs 'stacked2d', which computes the same function. SGF_JAX_CPU_KERNELS=0
turns the kernels off; SGF_JAX_VECTOR_WIDTH=4|8|16 builds them for that SIMD width instead of the
CPU's widest (vector_width_override). The build itself is ffi_build.py's, which an exported
artifact carries with this source so its loader can build the kernels too (exporter.py,
artifact.py).
"""
from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import os
import pathlib
import threading
import warnings

from sgf_jax.models import ffi_build

SOURCE = pathlib.Path(__file__).with_name("cpu_conv3d.cc")
ENV = "SGF_JAX_CPU_KERNELS"
WIDTH_ENV = "SGF_JAX_VECTOR_WIDTH"
# cpu_conv3d.cc's handler groups (SGF_BUILD_GROUP): a first build compiles up to this many parts
# of it at once, one per core (33.6 s as one compile, 20.6 s as two on 2 cores: benchmarks/kernel_build.py)
BUILD_PARTS = 5
CONV_TARGET = "sgf_conv3d"
WGRAD_TARGET = "sgf_conv3d_wgrad"
WINOGRAD_TARGET = "sgf_conv3d_winograd"
WINOGRAD_WGRAD_TARGET = "sgf_conv3d_winograd_wgrad"
MOMENTS_TARGET = "sgf_channel_moments"
DOTS_TARGET = "sgf_channel_dots"
CHEB_BASIS_TARGET = "sgf_cheb_basis"
CHEB_SUM_TARGET = "sgf_cheb_sum"
CHEB_LAYER_TARGET = "sgf_cheb_layer"
CHEB_WGRAD_TARGET = "sgf_cheb_wgrad"
ATTENTION_TARGET = "sgf_attention"
ATTENTION_BWD_TARGET = "sgf_attention_bwd"
_lock = threading.Lock()
_portable = contextvars.ContextVar("sgf_jax_cpu_kernels_portable", default=False)


@contextlib.contextmanager
def portable():
    """Within this context, functions traced make no call into these kernels (pure XLA), which a
    jax.export artifact's portable program needs (the exporter exports it inside). Affects tracing
    only, and jax.jit's trace cache does not see it: a function jitted and traced both inside and
    outside reuses its first trace, so jit a function of its own for each (exporter.py does).
    conv3d.portable is this context."""
    token = _portable.set(True)
    try:
        yield
    finally:
        _portable.reset(token)


def in_portable() -> bool:
    """Whether the current trace is inside portable()."""
    return _portable.get()


_platform = contextvars.ContextVar("sgf_jax_trace_platform", default=None)


@contextlib.contextmanager
def tracing_for(platform: str):
    """Within this context, functions traced choose their forms as on `platform` ('gpu', 'cpu')
    whatever this host runs: for 'gpu' no call into these kernels and the Pallas kernels compiled,
    not interpreted (attention_pallas). For lowering a GPU's program on a CPU host
    (`.trace(...).lower(lowering_platforms=("cuda",))`: benchmarks/gpu_roofline.py, tests); like
    portable(), affects tracing only and jax.jit's trace cache does not see it."""
    token = _platform.set(platform)
    try:
        yield
    finally:
        _platform.reset(token)


def lower_for_gpu(trace, device_kind: str = "NVIDIA H100 80GB HBM3"):
    """trace() (a function returning a jax.stages.Traced) run under tracing_for('gpu') and lowered
    for CUDA, on any host: the jax.stages.Lowered. jax >= 0.11's Pallas lowers Triton kernels only
    for a known GPU: without one the trace and lowering are redone under abstract_gpu(device_kind)."""
    try:
        with tracing_for("gpu"):
            return trace().lower(lowering_platforms=("cuda",))
    except RuntimeError as e:
        if "GPU" not in str(e):
            raise
        with tracing_for("gpu"), abstract_gpu(device_kind, why=e):
            return trace().lower(lowering_platforms=("cuda",))


@contextlib.contextmanager
def abstract_gpu(device_kind: str = "NVIDIA H100 80GB HBM3", axis: str = "gpu", why: Exception | None = None):
    """Within this context jax's Pallas lowers its Triton kernels for an abstract GPU of
    `device_kind` (an H100 by default, what the lent machines have): jax >= 0.11 asks the default
    device otherwise, and a host without a GPU (or a compile-only one: gpu_roofline --compile) has
    none. A one-device abstract mesh over `axis` (the jitted function's own mesh axis, if any)."""
    import jax
    try:
        from jax._src.mesh import AbstractDevice
        device = AbstractDevice(device_kind=device_kind, num_cores=None, platform="gpu")
        mesh = jax.sharding.AbstractMesh((1,), (axis,), axis_types=(jax.sharding.AxisType.Auto,),
                                         abstract_device=device)  # Auto: as training.sharding's mesh
    except (ImportError, TypeError, AttributeError) as e:
        raise RuntimeError(f"this jax lowers Pallas' GPU kernels only for a GPU ({why}) and takes no "
                           f"abstract one ({e})") from (why or e)
    with jax.sharding.use_abstract_mesh(mesh):
        yield


def trace_platform() -> str:
    """The platform traced functions choose their forms for: tracing_for's, else jax.default_backend()."""
    import jax
    return _platform.get() or jax.default_backend()


def usable(dtype) -> bool:
    """Whether a function traced now may call the kernels on `dtype` arrays: float32, JAX on one
    CPU device (XLA's SPMD partitioner would run an opaque call on the whole global batch on every
    device), outside portable(), and the library built."""
    import jax
    import jax.numpy as jnp

    return (jnp.dtype(dtype) == jnp.float32 and not _portable.get()
            and trace_platform() == "cpu" and jax.device_count() == 1 and load() is not None)


# FFI target name -> the library's exported handler symbol
TARGETS = {CONV_TARGET: "SgfConv3d", WGRAD_TARGET: "SgfConv3dWgrad", WINOGRAD_TARGET: "SgfConv3dWinograd",
           WINOGRAD_WGRAD_TARGET: "SgfConv3dWinogradWgrad", MOMENTS_TARGET: "SgfChannelMoments",
           DOTS_TARGET: "SgfChannelDots", CHEB_BASIS_TARGET: "SgfChebBasis", CHEB_SUM_TARGET: "SgfChebSum",
           CHEB_LAYER_TARGET: "SgfChebLayer", CHEB_WGRAD_TARGET: "SgfChebWgrad",
           ATTENTION_TARGET: "SgfAttention", ATTENTION_BWD_TARGET: "SgfAttentionBwd"}


@dataclasses.dataclass(frozen=True)
class Kernels:
    path: pathlib.Path
    vector_width: int  # floats per SIMD vector the library was built for (output channels pad to it)


BuildError = ffi_build.BuildError


def _cache_dir() -> pathlib.Path:
    from sgf_jax import runtime
    return runtime.cache_root() / "kernels"


def vector_width_override() -> int | None:
    """$SGF_JAX_VECTOR_WIDTH (4, 8 or 16 floats), the SIMD width to build the kernels for, or None:
    the widest the CPU has (16 with AVX-512, 8 with AVX2). 16 was as fast or faster than 8 on
    every AVX-512 CPU timed, Zen 4's, which runs 512-bit instructions as two 256-bit halves,
    included (benchmarks/README, "Session 20", "Session 32")."""
    value = os.environ.get(WIDTH_ENV, "").strip()
    if not value:
        return None
    if value not in ("4", "8", "16"):
        raise ValueError(f"${WIDTH_ENV}={value!r}: expected 4, 8 or 16 (floats per SIMD vector), "
                         f"or unset for the CPU's widest")
    return int(value)


def build(cache_dir: pathlib.Path | None = None) -> pathlib.Path:
    """Compile cpu_conv3d.cc for this machine (or reuse the cached build) -> the library's path."""
    width = vector_width_override()
    defines = {"SGF_JAX_VECTOR_WIDTH": width} if width else None
    return ffi_build.build(SOURCE, cache_dir or _cache_dir(), defines, parts=build_parts())


def build_parts() -> int:
    """Compiles of cpu_conv3d.cc at once in a first build: one per usable core, <= BUILD_PARTS."""
    return max(1, min(BUILD_PARTS, ffi_build.usable_cpus()))


_UNSET = object()
_loaded: object = _UNSET  # load()'s answer, once it has one (the targets are registered once per process)


def load() -> Kernels | None:
    """The built and registered kernels, or None (with one warning saying why) where they can't be had.
    Thread-safe: a caller that comes while another thread builds them waits for that build."""
    global _loaded
    with _lock:
        if _loaded is _UNSET:
            _loaded = _load()
        return _loaded


def _load() -> Kernels | None:
    if os.environ.get(ENV, "1") == "0":
        return None
    try:
        path = build()
        lib = ffi_build.register(path, TARGETS)
        width = int(lib.sgf_conv3d_vector_width())
    except (BuildError, OSError, AttributeError) as e:
        warnings.warn(f"sgf_jax: the C++ CPU kernels are unavailable, using the slower 'stacked2d' "
                      f"convolutions and XLA's BatchNorm sums instead ({ENV}=0 silences this): {e}",
                      RuntimeWarning,
                      stacklevel=3)
        return None
    return Kernels(path=path, vector_width=width)
