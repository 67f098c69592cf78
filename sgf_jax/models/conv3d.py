"""3D convolutions for the voxel CNNs, channel-last (B, X, Y, Z, C), with a per-backend lowering.

XLA's native 3D convolution is very slow on CPU; the lowerings here compute the same function
through faster primitives. ``impl``:
  'xla'        lax.conv_general_dilated in 3D (the reference; cuDNN on GPU).
  'stacked2d'  kernel depth folded into channels: kx shifted copies of the input stacked as channels,
               X folded into the batch, one 2D (ky, kz) convolution; 1^3 kernels are a plain matmul.
               Gradients by autodiff (again 2D convolutions, on XLA's Eigen kernels, which sgf_jax
               selects: sgf_jax/runtime.py). Pure XLA: what jax.export artifacts carry for CPU.
  'direct'     the project's C++ kernels (cpu_conv3d.cc via the XLA FFI, built on first use by
               cpu_kernels.py): a register-blocked direct convolution and kernel gradient, the input
               gradient as the same convolution of the padded output gradient with the flipped
               kernel; a custom VJP. The 3^3 and 5^3 convolutions with enough channels
               (winograd_applies) run all three in Winograd's F(2x2x2, 3x3x3) / F(2x2x2, 5x5x5)
               form instead (8 / 27 multiply-adds per output and channel pair, not 27 / 125;
               without_winograd() switches it off); a one-channel input that is mostly zeros
               (PoseNet's voxelised depth) runs over its nonzeros. Runs float32
               stride-1 convolutions (1^3 included: their kernel
               gradient is a GEMM XLA:CPU runs slowly) on a single CPU device; everything else
               (bfloat16, strides, several devices, no compiler, inside portable()) runs 'stacked2d'.
  'auto'       'direct' on CPU, 'xla' elsewhere, chosen at lowering time by
               lax.platform_dependent, so a function exported for several platforms (jax.export,
               inside portable()) runs the right lowering on each.
Parameters are named like flax.linen.Conv: 'kernel' (kx, ky, kz, Cin, Cout) and 'bias' (Cout,).
"""

from __future__ import annotations

import contextlib
import functools
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sgf_jax.models import cpu_kernels
from sgf_jax.models.norm import add_bias

IMPLS = ("auto", "xla", "stacked2d", "direct")

Array = jax.Array
Padding = str | int | Sequence[tuple[int, int]]


def _triple(v: int | Sequence[int], name: str) -> tuple[int, int, int]:
    if isinstance(v, int):
        return (v, v, v)
    v = tuple(int(a) for a in v)
    if len(v) != 3:
        raise ValueError(f"{name} must be an int or 3 ints, got {v}")
    return v  # type: ignore[return-value]


CPU_IMPL = "direct"  # what 'auto' runs on CPU; every other platform runs 'xla' (cuDNN on GPU)

# Within conv3d.portable(), 'auto' and 'direct' on CPU lower to 'stacked2d' (and BatchNorm to pure
# XLA): no call into the project's C++ kernels, which a jax.export artifact cannot carry to another
# process (sgf_jax.inference.exporter exports inside it). Affects tracing only.
portable = cpu_kernels.portable


def resolve_impl(impl: str, platform: str | None = None) -> str:
    """The lowering ``impl`` names on ``platform`` (default: cpu_kernels.trace_platform()); names are checked.
    On CPU, 'direct' itself runs 'stacked2d' where its kernels don't apply (conv3d_direct)."""
    if impl not in IMPLS:
        raise ValueError(f"conv3d impl must be one of {IMPLS}, got {impl!r}")
    if impl == "auto":
        return CPU_IMPL if (platform or cpu_kernels.trace_platform()) == "cpu" else "xla"
    return impl


def _dispatch(table: dict, impl: str, *args):
    """table[impl](*args); for 'auto', per platform at lowering time (never a runtime branch)."""
    if impl not in IMPLS:
        raise ValueError(f"conv3d impl must be one of {IMPLS}, got {impl!r}")
    if impl != "auto":
        return table[impl](*args)
    return lax.platform_dependent(*args, cpu=table[CPU_IMPL], default=table["xla"])


def _pads(padding: Padding, kernel: tuple[int, int, int]) -> tuple[tuple[int, int], ...]:
    """Explicit (lo, hi) pads per spatial axis for stride-1-style 'SAME' / 'VALID' / int / pairs."""
    if isinstance(padding, str):
        p = padding.upper()
        if p == "VALID":
            return ((0, 0),) * 3
        if p == "SAME":
            return tuple(((k - 1) // 2, k - 1 - (k - 1) // 2) for k in kernel)
        raise ValueError(f"padding must be 'SAME', 'VALID', an int or 3 (lo, hi) pairs, got {padding!r}")
    if isinstance(padding, int):
        return ((padding, padding),) * 3
    pads = tuple((int(lo), int(hi)) for lo, hi in padding)
    if len(pads) != 3:
        raise ValueError(f"padding needs 3 (lo, hi) pairs, got {padding!r}")
    return pads


def _pad_spatial(x: Array, pads) -> Array:
    """Zero-pad the three spatial axes of (B,X,Y,Z,C) by ((lo, hi),) * 3; negative values crop
    (lax.pad's rule, which lax.conv's padding follows; jnp.pad rejects them on jax 0.12.1 and
    cropped on 0.10.2)."""
    cfg = [(0, 0, 0)] + [(int(lo), int(hi), 0) for lo, hi in pads] + [(0, 0, 0)]
    return lax.pad(x, jnp.zeros((), x.dtype), cfg)


def _same_pads_strided(size: int, k: int, s: int) -> tuple[int, int]:
    """TF/XLA 'SAME' pads for a strided conv: output ceil(size / s)."""
    out = -(-size // s)
    total = max((out - 1) * s + k - size, 0)
    return (total // 2, total - total // 2)


def conv3d_xla(x: Array, kernel: Array, strides, pads) -> Array:
    """x (B,X,Y,Z,Cin), kernel (kx,ky,kz,Cin,Cout) -> (B,X',Y',Z',Cout) via XLA's 3D conv."""
    return lax.conv_general_dilated(
        x, kernel, window_strides=strides, padding=pads,
        dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))


def conv3d_stacked2d(x: Array, kernel: Array, strides, pads) -> Array:
    """Same as conv3d_xla: kx depth-shifted copies stacked as channels, one 2D conv over (Y, Z)."""
    kx, ky, kz, cin, cout = kernel.shape
    sx, sy, sz = strides
    b = x.shape[0]
    if (kx, ky, kz) == (1, 1, 1) and all(p == (0, 0) for p in pads):
        # a 1^3 conv is a matmul over channels
        return jnp.dot(x[:, ::sx, ::sy, ::sz], kernel[0, 0, 0])
    x = _pad_spatial(x, (pads[0], (0, 0), (0, 0)))
    xo = (x.shape[1] - kx) // sx + 1
    # (B, X', Y, Z, kx*Cin): channel index dx*Cin + c
    cols = [lax.slice_in_dim(x, dx, dx + (xo - 1) * sx + 1, sx, axis=1) for dx in range(kx)]
    xs = jnp.concatenate(cols, axis=-1) if kx > 1 else cols[0]
    xs = xs.reshape((b * xo,) + xs.shape[2:])                      # (B*X', Y, Z, kx*Cin)
    k2 = jnp.transpose(kernel, (1, 2, 0, 3, 4)).reshape(ky, kz, kx * cin, cout)
    y = lax.conv_general_dilated(
        xs, k2, window_strides=(sy, sz), padding=pads[1:],
        dimension_numbers=("NHWC", "HWIO", "NHWC"))              # (B*X', Y', Z', Cout)
    return y.reshape((b, xo) + y.shape[1:])


def direct_supported(x_dtype, kernel_shape, strides) -> bool:
    """Whether 'direct' runs this conv on the project's C++ kernels (cpu_kernels.py): float32,
    stride 1, JAX on one CPU device (XLA's SPMD partitioner would run an
    opaque kernel on the whole global batch on every device), outside portable(), kernels built."""
    return tuple(strides) == (1, 1, 1) and cpu_kernels.usable(x_dtype)


def _zero_rows(pads) -> dict:
    """The kernels' attributes: rows of padding (zeros) at each end of x and y, whose taps they skip."""
    (xl, xh), (yl, yh) = pads[0], pads[1]
    return dict(x_lo=np.int64(max(xl, 0)), x_hi=np.int64(max(xh, 0)), y_lo=np.int64(max(yl, 0)),
                y_hi=np.int64(max(yh, 0)))


def _ffi_conv(xp: Array, kernel: Array, pads) -> Array:
    """VALID stride-1 conv of xp (padded by `pads`, ((lo, hi),) * 3) by the C++ kernel (output
    channels padded to its vector width)."""
    width = cpu_kernels.load().vector_width
    kx, ky, kz, _, cout = kernel.shape
    pad = -cout % width
    kp = jnp.pad(kernel, ((0, 0),) * 4 + ((0, pad),)) if pad else kernel
    b, px, py, pz, _ = xp.shape
    out = jax.ShapeDtypeStruct((b, px - kx + 1, py - ky + 1, pz - kz + 1, cout), jnp.float32)
    return jax.ffi.ffi_call(cpu_kernels.CONV_TARGET, out, vmap_method="sequential")(xp, kp, **_zero_rows(pads))


# Winograd F(2x2x2, 3x3x3) and F(2x2x2, 5x5x5) (cpu_conv3d.cc): the stride-1 3^3 and 5^3
# convolutions with at least this many input and output channels, and twice as many on one side,
# run forward pass and both gradients in Winograd's form (8 multiply-adds per output and channel
# pair instead of 27, 27 instead of 125, plus the transforms' cost per channel). On the Zen 2 box,
# 3^3 fwd+bwd: 8 -> 8 channels 3.1 ms vs 2.9 direct, 8 -> 16 4.2 vs 5.5, 16 -> 16 6.2 vs 8.5 (batch
# 8, 16^3), 32 -> 32 at 44^3 52 vs 96 (benchmarks/README.md, "Session 10"); 5^3 on the Zen 3 box:
# "Session 16".
# Read at trace time.
WINOGRAD_MIN_CHANNELS = 8
# G of F(2, 3), the kernel's transform along one axis, in 3D: U = G g G^T per axis is one matrix
# (64, 27) = G (x) G (x) G on the flattened taps, so the transform is one GEMM (no transposes)
_WINOGRAD_G = np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float32)
_WINOGRAD_G3 = np.kron(np.kron(_WINOGRAD_G, _WINOGRAD_G), _WINOGRAD_G)
# G of F(2, 5) (the 5^3 kernels: 216 transformed positions per 2x2x2 outputs, 27 multiply-adds per
# output and channel pair instead of 125; Lavin & Gray's construction at 0, 1, -1, 2, -2 and
# infinity, whose B^T and A^T are in cpu_conv3d.cc), in float64 until the 3D product is cast
_G5 = np.array([[1 / 4, 0, 0, 0, 0], [-1 / 6, -1 / 6, -1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6, 1 / 6, -1 / 6],
                [1 / 24, 1 / 12, 1 / 6, 1 / 3, 2 / 3], [1 / 24, -1 / 12, 1 / 6, -1 / 3, 2 / 3], [0, 0, 0, 0, 1]])
_WINOGRAD_G5_3 = np.kron(np.kron(_G5, _G5), _G5).astype(np.float32)
_WINOGRAD_G3D = {3: _WINOGRAD_G3, 5: _WINOGRAD_G5_3}  # kernel size -> (positions, taps)


@contextlib.contextmanager
def without_winograd():
    """Within it 'direct' runs every convolution in the direct 27-tap form: the 'direct27' baseline
    of benchmarks/conv3d.py and networks.py, and the direct kernels' tests. Affects tracing only
    (a function jitted and traced before keeps the form it was traced with)."""
    global WINOGRAD_MIN_CHANNELS
    saved, WINOGRAD_MIN_CHANNELS = WINOGRAD_MIN_CHANNELS, 1 << 62
    try:
        yield
    finally:
        WINOGRAD_MIN_CHANNELS = saved


def winograd_applies(kernel_shape) -> bool:
    """Whether the 'direct' lowering runs this stride-1 kernel (kx, ky, kz, Cin, Cout) as Winograd
    (3^3: F(2, 3); 5^3: F(2, 5))."""
    lo, hi = sorted(kernel_shape[3:])
    k = tuple(kernel_shape[:3])
    return (k in ((3, 3, 3), (5, 5, 5)) and lo >= WINOGRAD_MIN_CHANNELS
            and hi >= 2 * WINOGRAD_MIN_CHANNELS)


def _winograd_input(xp: Array, width: int, k: int = 3) -> Array:
    """xp as the Winograd kernels take it: odd output extents (xp's minus k - 1) made even by a row
    of zeros (whose outputs are cropped), channels zero-padded to a multiple of the vector width."""
    extra = [(n - k + 1) % 2 for n in xp.shape[1:4]]
    cpad = -xp.shape[-1] % width
    if any(extra) or cpad:
        xp = jnp.pad(xp, ((0, 0),) + tuple((0, e) for e in extra) + ((0, cpad),))
    return xp


def _ffi_winograd(xp: Array, kernel: Array) -> Array:
    """VALID stride-1 conv of xp by the 3^3 or 5^3 kernel in Winograd's form (C++ kernel)."""
    width = cpu_kernels.load().vector_width
    k, *_, cin, cout = kernel.shape
    g3 = _WINOGRAD_G3D[k]
    xw = _winograd_input(xp, width, k)
    kp = jnp.pad(kernel.reshape(k ** 3, cin, cout), ((0, 0), (0, xw.shape[-1] - cin), (0, -cout % width)))
    u = (jnp.asarray(g3) @ kp.reshape(k ** 3, -1)).reshape(len(g3), xw.shape[-1], -1)
    even = tuple(n - k + 1 for n in xw.shape[1:4])
    y = jax.ffi.ffi_call(cpu_kernels.WINOGRAD_TARGET, jax.ShapeDtypeStruct((xp.shape[0], *even, cout), jnp.float32),
                         vmap_method="sequential")(xw, u)
    out = tuple(n - k + 1 for n in xp.shape[1:4])
    return y if even == out else y[:, :out[0], :out[1], :out[2]]


def _winograd_wgrad(xp: Array, g: Array, kernel_shape) -> Array:
    """The 3^3 or 5^3 kernel's gradient from xp and the output gradient g, in Winograd's form: the
    64 or 216 transformed positions' sums by the C++ kernel, then dw = G^T dU G."""
    width = cpu_kernels.load().vector_width
    k, *_, cin, cout = kernel_shape
    g3 = _WINOGRAD_G3D[k]
    xw = _winograd_input(xp, width, k)
    cp, op = xw.shape[-1], cout + -cout % width
    du = jax.ffi.ffi_call(cpu_kernels.WINOGRAD_WGRAD_TARGET, jax.ShapeDtypeStruct((len(g3), cp, op), jnp.float32),
                          vmap_method="sequential")(xw, g)
    dw = (jnp.asarray(g3.T) @ du.reshape(len(g3), -1)).reshape(k ** 3, cp, op)
    return dw[:, :cin, :cout].reshape(k, k, k, cin, cout)


def _direct_fwd(x, kernel, pads):
    xp = _pad_spatial(x, pads)
    if winograd_applies(kernel.shape):
        return _ffi_winograd(xp, kernel), (xp, kernel)
    return _ffi_conv(xp, kernel, pads), (xp, kernel)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _direct(x: Array, kernel: Array, pads) -> Array:
    return _direct_fwd(x, kernel, pads)[0]


def _direct_bwd(pads, res, g):
    xp, kernel = res
    ks = kernel.shape[:3]
    if winograd_applies(kernel.shape):
        dk = _winograd_wgrad(xp, g, kernel.shape)
    else:
        dk = jax.ffi.ffi_call(cpu_kernels.WGRAD_TARGET, jax.ShapeDtypeStruct(kernel.shape, jnp.float32),
                              vmap_method="sequential")(xp, g, **_zero_rows(pads))
    cin = kernel.shape[3]
    if 2 * cin <= cpu_kernels.load().vector_width:
        # few input channels (the 1-channel front conv): the kernel would compute mostly padding
        # lanes; the stacked form's input gradient is faster (and unused when x is data)
        x = xp[(slice(None),) + tuple(slice(lo, n - hi) for (lo, hi), n in zip(pads, xp.shape[1:4]))]
        dx = jax.vjp(lambda x: conv3d_stacked2d(x, kernel, (1, 1, 1), pads), x)[1](g)[0]
        return dx, dk
    # the input gradient: the full correlation of g with the flipped kernel, channels swapped,
    # cropped to the unpadded input (pads (k-1-lo, k-1-hi))
    gpads = tuple((k - 1 - lo, k - 1 - hi) for k, (lo, hi) in zip(ks, pads))
    gp = _pad_spatial(g, gpads)
    flipped = jnp.swapaxes(kernel[::-1, ::-1, ::-1], 3, 4)
    dx = _ffi_winograd(gp, flipped) if winograd_applies(kernel.shape) else _ffi_conv(gp, flipped, gpads)
    return dx, dk


_direct.defvjp(_direct_fwd, _direct_bwd)


def conv3d_direct(x: Array, kernel: Array, strides, pads) -> Array:
    """Same as conv3d_xla by the C++ kernels (float32, stride 1; other cases run 'stacked2d')."""
    if not direct_supported(x.dtype, kernel.shape, strides):
        return conv3d_stacked2d(x, kernel, strides, pads)
    return _direct(x, kernel, tuple(tuple(p) for p in pads))


_CONV = {"xla": conv3d_xla, "stacked2d": conv3d_stacked2d, "direct": conv3d_direct}


def conv3d(x: Array, kernel: Array, strides=1, padding: Padding = "SAME", impl: str = "auto") -> Array:
    """3D cross-correlation like nn.Conv: x (B,X,Y,Z,Cin), kernel (kx,ky,kz,Cin,Cout)."""
    if x.ndim != 5:
        raise ValueError(f"conv3d expects (B,X,Y,Z,C) input, got shape {x.shape}")
    if x.shape[-1] != kernel.shape[3]:
        raise ValueError(f"conv3d: input has {x.shape[-1]} channels, kernel expects {kernel.shape[3]}")
    strides = _triple(strides, "strides")
    ks = tuple(kernel.shape[:3])
    if isinstance(padding, str) and padding.upper() == "SAME" and strides != (1, 1, 1):
        pads = tuple(_same_pads_strided(n, k, s) for n, k, s in zip(x.shape[1:4], ks, strides))
    else:
        pads = _pads(padding, ks)
    conv = {k: functools.partial(f, strides=strides, pads=pads) for k, f in _CONV.items()}
    return _dispatch(conv, impl, x, kernel)


def conv_transpose3d(x: Array, kernel: Array, strides=2, impl: str = "auto") -> Array:
    """Transposed conv with kernel == stride (no overlap), like nn.ConvTranspose(padding='VALID').

    x (B,X,Y,Z,Cin), kernel (k,k,k,Cin,Cout) with k == stride -> (B,kX,kY,kZ,Cout). Every output
    cell gets exactly one kernel tap: out[b, k*i+a, ...] = x[b, i, ...] @ kernel[k-1-a, ...] (the
    tap order of flax's nn.ConvTranspose / lax.conv_transpose; PyTorch's ConvTranspose3d uses
    kernel[a], so PyTorch weights are flipped on all three spatial axes when ported).
    """
    strides = _triple(strides, "strides")
    ks = tuple(kernel.shape[:3])
    if ks != strides:
        raise ValueError(f"conv_transpose3d supports kernel_size == strides only, got {ks} vs {strides}")
    fns = {"xla": functools.partial(conv_transpose3d_xla, strides=strides),
           "stacked2d": conv_transpose3d_matmul, "direct": conv_transpose3d_matmul}
    return _dispatch(fns, impl, x, kernel)


def conv_transpose3d_xla(x: Array, kernel: Array, strides) -> Array:
    return lax.conv_transpose(x, kernel, strides, "VALID", dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))


def conv_transpose3d_matmul(x: Array, kernel: Array) -> Array:
    """kernel == stride: one matmul to the k^3 sub-grids, interleaved by a transpose.

    Written as a plain (B X Y Z, Cin) @ (Cin, k^3 Cout) product and one transpose, so that the
    backward takes the output gradient back through that transpose once and both gradient
    products read the same copy (as an einsum to the interleaved layout, XLA:CPU transposed the
    gradient for each of them; benchmarks/README, "Session 21")."""
    b, nx, ny, nz, cin = x.shape
    kx, ky, kz, _, cout = kernel.shape
    w = jnp.moveaxis(kernel[::-1, ::-1, ::-1], 3, 0).reshape(cin, kx * ky * kz * cout)  # (c, aefo)
    y = jnp.dot(x.reshape(b * nx * ny * nz, cin), w).reshape(b, nx, ny, nz, kx, ky, kz, cout)
    y = y.transpose(0, 1, 4, 2, 5, 3, 6, 7)  # (B,X,kx,Y,ky,Z,kz,Cout)
    return y.reshape(b, nx * kx, ny * ky, nz * kz, cout)


def _params(mod: nn.Module, x: Array):
    """A Conv3D / ConvTranspose3D's 'kernel' (k,k,k,Cin,Cout) and 'bias', promoted with x to the
    compute dtype -> (x, kernel, bias or None)."""
    ks = _triple(mod.kernel_size, "kernel_size")
    kernel = mod.param("kernel", mod.kernel_init, ks + (x.shape[-1], mod.features), mod.param_dtype)
    bias = (mod.param("bias", mod.bias_init, (mod.features,), mod.param_dtype)
            if mod.use_bias else None)
    return nn.dtypes.promote_dtype(x, kernel, bias, dtype=mod.dtype)


class Conv3D(nn.Module):
    """nn.Conv-like 3D convolution: (B,X,Y,Z,Cin) -> (B,X',Y',Z',features)."""

    features: int
    kernel_size: int | Sequence[int]
    strides: int | Sequence[int] = 1
    padding: Padding = "SAME"
    use_bias: bool = True
    kernel_init: Callable = nn.initializers.lecun_normal()
    bias_init: Callable = nn.initializers.zeros_init()
    dtype: Any = None
    param_dtype: Any = jnp.float32
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: Array, defer_bias: bool = False):
        """-> y; with ``defer_bias``, (y without the bias, bias or None): for a BatchNorm that adds
        it itself (norm.BatchNorm's ``shift``), saving a pass over y."""
        x, kernel, bias = _params(self, x)
        y = conv3d(x, kernel, self.strides, self.padding, self.impl)
        if defer_bias:
            return y, bias
        return y if bias is None else add_bias(y, bias)


class ConvTranspose3D(nn.Module):
    """nn.ConvTranspose-like 3D upsampling with kernel == stride: (B,X,Y,Z,Cin) -> (B,sX,sY,sZ,features)."""

    features: int
    kernel_size: int | Sequence[int] = 2
    strides: int | Sequence[int] = 2
    use_bias: bool = True
    kernel_init: Callable = nn.initializers.lecun_normal()
    bias_init: Callable = nn.initializers.zeros_init()
    dtype: Any = None
    param_dtype: Any = jnp.float32
    impl: str = "auto"

    @nn.compact
    def __call__(self, x: Array, defer_bias: bool = False):
        """-> y; with ``defer_bias``, (y without the bias, bias or None): for a BatchNorm that adds
        it itself (norm.BatchNorm's ``shift``), saving a pass over y."""
        x, kernel, bias = _params(self, x)
        y = conv_transpose3d(x, kernel, self.strides, self.impl)
        if defer_bias:
            return y, bias
        return y if bias is None else add_bias(y, bias)
