"""Every conv3d lowering computes the same function and the same gradients as XLA's native 3D conv.

Tolerance: float32, unit-normal inputs; outputs and gradients agree to 2e-5 of the reference's
largest magnitude (observed ~2e-6: only summation order differs).
"""

import contextlib
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.models import conv3d as c3
from sgf_jax.models import cpu_kernels, ffi_build

RTOL = 2e-5
FAST = [i for i in c3.IMPLS if i not in ("auto", "xla")]


RTOL_F25 = 5 * RTOL  # Winograd F(2, 5) (the 5^3 kernels): transform constants up to 5 and 1/24 per axis


def _close(a, b, rtol=RTOL):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=0, atol=rtol * max(np.abs(b).max(), 1e-6))


def _randn(seed, shape):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape), jnp.float32)


def _grads(fn, x, w):
    """Output and (d/dx, d/dw) of a fixed random linear functional of fn(x, w)."""
    y = fn(x, w)
    probe = _randn(7, y.shape)
    gx, gw = jax.grad(lambda x, w: jnp.sum(fn(x, w) * probe), argnums=(0, 1))(x, w)
    return y, gx, gw


# (kernel, strides, Cin, Cout, spatial shape): PoseNet k7 / k3 / k1, VoxelNet k1 / k3 / k5, strides.
CASES = [
    (7, 1, 1, 4, (9, 8, 10)),
    (3, 1, 3, 5, (6, 7, 5)),
    (1, 1, 3, 5, (4, 5, 6)),
    (5, 1, 2, 3, (7, 6, 5)),
    (3, 2, 2, 3, (8, 7, 6)),
    (1, 2, 3, 2, (5, 6, 4)),
]


@pytest.mark.parametrize("impl", FAST)
@pytest.mark.parametrize("k,s,cin,cout,shape", CASES)
def test_conv3d_matches_xla(impl, k, s, cin, cout, shape):
    x = _randn(k * 10 + s, (2,) + shape + (cin,))
    w = _randn(k * 10 + s + 1, (k, k, k, cin, cout))

    @jax.jit
    def both(x, w):
        return [_grads(lambda a, b: c3.conv3d(a, b, s, "SAME", i), x, w) for i in ("xla", impl)]

    ref, got = both(x, w)
    for g, r in zip(got, ref):
        _close(g, r)


@pytest.mark.parametrize("impl", FAST)
def test_conv3d_valid_and_explicit_padding(impl):
    x, w = _randn(0, (1, 6, 5, 7, 2)), _randn(1, (3, 3, 3, 2, 3))
    pads = ("VALID", 2, ((0, 1), (2, 0), (1, 1)))
    out = jax.jit(lambda x, w: [[c3.conv3d(x, w, 1, p, i) for i in (impl, "xla")] for p in pads])(x, w)
    for got, ref in out:
        _close(got, ref)


@pytest.mark.parametrize("impl", FAST)
def test_conv_transpose3d_matches_xla(impl):
    x, w = _randn(0, (2, 3, 4, 2, 3)), _randn(1, (2, 2, 2, 3, 4))
    ref, got = jax.jit(lambda x, w: [
        _grads(lambda a, b: c3.conv_transpose3d(a, b, 2, i), x, w) for i in ("xla", impl)])(x, w)
    assert got[0].shape == (2, 6, 8, 4, 4)
    for g, r in zip(got, ref):
        _close(g, r)


@pytest.mark.parametrize("impl", c3.IMPLS)
def test_modules_match_flax_conv(impl):
    """Same parameter tree and outputs as nn.Conv / nn.ConvTranspose, so params are interchangeable."""
    x = _randn(0, (1, 4, 4, 4, 3))
    pairs = [(nn.Conv(5, (3, 3, 3)), c3.Conv3D(5, 3, impl=impl)),
             (nn.ConvTranspose(5, (2, 2, 2), (2, 2, 2), padding="VALID"), c3.ConvTranspose3D(5, impl=impl))]
    for ref, mod in pairs:
        shapes = jax.eval_shape(ref.init, jax.random.PRNGKey(0), x)
        assert jax.eval_shape(mod.init, jax.random.PRNGKey(0), x) == shapes
        v = jax.tree.map(lambda s: _randn(s.size, s.shape), shapes)  # non-zero bias too
        got, want = jax.jit(lambda v, x: (mod.apply(v, x), ref.apply(v, x)))(v, x)
        _close(got, want)


def test_bfloat16_gradients():
    """Every path (incl. the FFT kernel gradient of large few-channel kernels) runs in bfloat16."""
    x = _randn(0, (1, 6, 6, 6, 1)).astype(jnp.bfloat16)
    w = _randn(1, (5, 5, 5, 1, 2)).astype(jnp.bfloat16)
    loss = lambda i: lambda x, w: jnp.sum(c3.conv3d(x, w, 1, "SAME", i).astype(jnp.float32) ** 2)
    got, ref = jax.jit(lambda x, w: [jax.grad(loss(i), argnums=(0, 1))(x, w) for i in ("stacked2d", "xla")])(x, w)
    for g, r in zip(got, ref):
        assert g.dtype == jnp.bfloat16
        np.testing.assert_allclose(np.float32(g), np.float32(r), atol=0.02 * float(jnp.abs(r.astype(jnp.float32)).max()))


def test_module_dtype_and_no_bias():
    x = jnp.ones((1, 4, 4, 4, 2))
    mod = c3.Conv3D(3, 3, use_bias=False, dtype=jnp.bfloat16)
    v = jax.eval_shape(mod.init, jax.random.PRNGKey(0), x)
    assert set(v["params"]) == {"kernel"} and v["params"]["kernel"].dtype == jnp.float32
    assert jax.eval_shape(mod.apply, v, x).dtype == jnp.bfloat16


def _kernels_or_skip():
    if ffi_build.compiler() is None:
        pytest.skip("no C++ compiler: 'direct' runs 'stacked2d' here")
    assert cpu_kernels.load() is not None, "a compiler is there, but the kernels did not build"


def test_auto_is_chosen_per_platform_at_lowering():
    """'auto' lowers to the CPU form alone on CPU (no runtime branch): the C++ kernels, or inside
    portable() the stacked 2D form; an export (inside portable()) for CPU and CUDA carries both
    forms, picked by the platform it is compiled for."""
    _kernels_or_skip()
    assert c3.resolve_impl("auto", "cpu") == c3.CPU_IMPL == "direct" and c3.resolve_impl("auto", "cuda") == "xla"
    x, w = jnp.ones((1, 4, 4, 4, 2)), jnp.ones((3, 3, 3, 2, 3))
    f = lambda i: jax.jit(lambda x, w: c3.conv3d(x, w, 1, "SAME", i))
    hlo = lambda i: f(i).lower(x, w).compile().as_text()
    assert "conditional" not in hlo("auto")
    assert cpu_kernels.CONV_TARGET in hlo("auto") and "b01f_01io->b01f" not in hlo("auto")
    with c3.portable():
        assert "b01f_01io->b01f" in hlo("auto")  # the 2D convolution of the stacked form
        assert cpu_kernels.CONV_TARGET not in hlo("auto") and cpu_kernels.CONV_TARGET not in hlo("direct")
        exp = jax.export.export(f("auto"), platforms=("cpu", "cuda"))(x, w)
    assert exp.platforms == ("cpu", "cuda")
    assert "stablehlo.case" in exp.mlir_module()  # resolved when compiled for one platform
    _close(exp.call(x, w), c3.conv3d(x, w, 1, "SAME", "xla"))


# (batch, spatial, Cin, Cout, k): channel counts that fill 1, 2, 3 and 5 SIMD vectors with tails,
# z extents that split into unequal register blocks, more output rows than one gradient chunk,
# the 1-channel 7^3 front conv, a 1^3 conv (a GEMM through the same kernels)
DIRECT_CASES = [
    (2, (5, 6, 13), 3, 37, 3),
    (1, (4, 5, 30), 33, 70, 3),
    (3, (6, 4, 5), 20, 16, 5),
    (1, (9, 9, 9), 1, 16, 7),
    (1, (3, 4, 3), 64, 9, 3),
    (2, (4, 5, 6), 32, 21, 1),
]


@pytest.mark.parametrize("b,shape,cin,cout,k", DIRECT_CASES)
def test_direct_kernels_match_xla(b, shape, cin, cout, k):
    """The C++ kernels themselves (not a fallback, not Winograd's form): values and both gradients,
    SAME padding."""
    _kernels_or_skip()
    x, w = _randn(cin, (b,) + shape + (cin,)), _randn(cout, (k, k, k, cin, cout))
    fn = lambda i: jax.jit(lambda x, w: _grads(lambda a, b: c3.conv3d(a, b, 1, "SAME", i), x, w))
    with c3.without_winograd():
        text = fn("direct").lower(x, w).compile().as_text()
        got = fn("direct")(x, w)
    assert cpu_kernels.CONV_TARGET in text and cpu_kernels.WGRAD_TARGET in text
    assert cpu_kernels.WINOGRAD_TARGET not in text
    for g, r in zip(got, fn("xla")(x, w)):
        _close(g, r)


# (batch, spatial, Cin, Cout, padding): even and odd extents (a row of zeros added and cropped),
# channel counts with vector tails, several tile chunks, padding wider than 1 and negative (the
# input gradient's crop), a 1-wide axis; and channels enough for a dU > 1 MB, whose kernel gradient
# runs in passes of the tiles (several here) instead of partial sums per share (cpu_conv3d.cc)
WINOGRAD_CASES = [
    (2, (6, 8, 10), 16, 16, "SAME"),
    (1, (5, 7, 9), 20, 37, "SAME"),
    (3, (4, 3, 6), 33, 17, ((0, 2), (1, 1), (2, 0))),
    (1, (9, 1, 8), 16, 24, ((1, 1), (2, 2), (0, 0))),
    (2, (12, 12, 12), 16, 16, "VALID"),
    (8, (6, 5, 6), 80, 72, "SAME"),
]


@pytest.mark.parametrize("k", [3, 5])
@pytest.mark.parametrize("b,shape,cin,cout,pads", WINOGRAD_CASES)
def test_winograd_kernels_match_xla(b, shape, cin, cout, pads, k):
    """The 3^3 and 5^3 convolutions with >= WINOGRAD_MIN_CHANNELS channels run forward, input
    gradient and kernel gradient in Winograd's F(2x2x2, 3x3x3) / F(2x2x2, 5x5x5) form: the same
    values (to round-off: ~1e-6 of the largest for F(2, 3), ~1e-5 for F(2, 5))."""
    _kernels_or_skip()
    assert c3.winograd_applies((k, k, k, cin, cout)) and not c3.winograd_applies((7, 7, 7, cin, cout))
    x, w = _randn(cin, (b,) + shape + (cin,)), _randn(cout, (k, k, k, cin, cout))
    fn = lambda i: jax.jit(lambda x, w: _grads(lambda a, b: c3.conv3d(a, b, 1, pads, i), x, w))
    text = fn("direct").lower(x, w).compile().as_text()
    assert cpu_kernels.WINOGRAD_TARGET in text and cpu_kernels.WINOGRAD_WGRAD_TARGET in text
    assert cpu_kernels.CONV_TARGET + "\"" not in text and cpu_kernels.WGRAD_TARGET not in text
    for g, r in zip(fn("direct")(x, w), fn("xla")(x, w)):
        _close(g, r, RTOL if k == 3 else RTOL_F25)


def test_winograd_under_vmap_and_switched_off():
    _kernels_or_skip()
    x, w = _randn(0, (2, 1, 6, 5, 4, 16)), _randn(1, (3, 3, 3, 16, 16))
    f = jax.jit(jax.vmap(lambda x: c3.conv3d(x, w, 1, "SAME", "direct")))
    assert cpu_kernels.WINOGRAD_TARGET in f.lower(x).compile().as_text()
    _close(f(x), jax.vmap(lambda x: c3.conv3d(x, w, 1, "SAME", "xla"))(x))
    with c3.without_winograd():
        g = jax.jit(jax.vmap(lambda x: c3.conv3d(x, w, 1, "SAME", "direct")))  # a new trace
        assert cpu_kernels.WINOGRAD_TARGET not in g.lower(x).compile().as_text()
    assert c3.winograd_applies(w.shape)  # restored on leaving


@pytest.mark.parametrize("size,c", [(3, 16), (5, 16), (3, 96)])
def test_winograd_kernel_gradient_is_bitwise_reproducible(size, c):
    """Like the direct kernel gradient: fixed shares of the tile chunks, added in share order; or
    (96 channels: a 2.4 MB dU) in passes, each position summed by one thread in pass order."""
    _kernels_or_skip()
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=(2, 12, 12, 12, c)).astype(np.float32))  # 432 tiles: 4 chunks / 3 passes (3^3)
    k = jnp.asarray(rng.normal(size=(size, size, size, c, c)).astype(np.float32))
    grad = jax.jit(jax.grad(lambda k: jnp.sum(jnp.sin(c3.conv3d(x, k, 1, "SAME", "direct")))))
    assert cpu_kernels.WINOGRAD_WGRAD_TARGET in grad.lower(k).compile().as_text()
    first = np.asarray(grad(k))
    for _ in range(3):
        np.testing.assert_array_equal(np.asarray(grad(k)), first)


def test_direct_under_vmap_and_explicit_padding():
    _kernels_or_skip()
    x, w = _randn(0, (3, 1, 5, 6, 4, 8)), _randn(1, (3, 3, 3, 8, 17))
    pads = ((0, 2), (1, 1), (2, 0))
    f = lambda i: jax.vmap(lambda x: c3.conv3d(x, w, 1, pads, i))
    with c3.without_winograd():
        got = jax.jit(f("direct"))(x)
    _close(got, f("xla")(x))


@pytest.mark.parametrize("pads", [3, ((3, 0), (0, 4), (1, 1))])
def test_direct_with_padding_wider_than_the_kernel(pads):
    """The kernels skip the taps of padding rows (passed as attributes), also where the padding is
    wider than k - 1 (the input gradient's padding goes negative: a crop)."""
    _kernels_or_skip()
    x, w = _randn(0, (2, 5, 6, 7, 8)), _randn(1, (3, 3, 3, 8, 16))
    fn = lambda i: jax.jit(lambda x, w: _grads(lambda a, b: c3.conv3d(a, b, 1, pads, i), x, w))
    with c3.without_winograd():
        assert cpu_kernels.CONV_TARGET + '"' in fn("direct").lower(x, w).compile().as_text()
        got = fn("direct")(x, w)
    for g, r in zip(got, fn("xla")(x, w)):
        _close(g, r)


def test_direct_falls_back_without_kernels(monkeypatch):
    """No compiler (or a failed build): 'direct' and 'auto' run the stacked form, same values."""
    monkeypatch.setattr(cpu_kernels, "load", lambda: None)
    x, w = _randn(0, (1, 5, 5, 5, 2)), _randn(1, (3, 3, 3, 2, 3))
    f = jax.jit(lambda x, w: _grads(lambda a, b: c3.conv3d(a, b, 1, "SAME", "direct"), x, w))
    assert cpu_kernels.CONV_TARGET not in f.lower(x, w).compile().as_text()
    for g, r in zip(f(x, w), _grads(lambda a, b: c3.conv3d(a, b, 1, "SAME", "xla"), x, w)):
        _close(g, r)


def test_kernel_build_errors_say_why(tmp_path, monkeypatch):
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(ffi_build.shutil, "which", lambda name: None)
    with pytest.raises(cpu_kernels.BuildError, match="no C.. compiler"):
        cpu_kernels.build(tmp_path)
    bad = tmp_path / "cxx"
    bad.write_text("#!/bin/sh\necho 'fake 1.0'\n[ \"$1\" = --version ] && exit 0\necho 'boom: no such header' >&2\nexit 1\n")
    bad.chmod(0o755)
    monkeypatch.setattr(ffi_build.shutil, "which", lambda name: str(bad) if name == str(bad) else None)
    monkeypatch.setenv("CXX", str(bad))
    with pytest.raises(cpu_kernels.BuildError, match="(?s)cpu_conv3d.cc failed.*boom: no such header"):
        cpu_kernels.build(tmp_path)
    assert not list(tmp_path.glob("*.so")) and not list(tmp_path.glob("*.tmp"))  # nothing half-written left
    monkeypatch.setattr(cpu_kernels, "build", lambda: (_ for _ in ()).throw(cpu_kernels.BuildError("boom")))
    with pytest.warns(RuntimeWarning, match="stacked2d.*boom"):
        assert cpu_kernels._load() is None
    monkeypatch.setenv(cpu_kernels.ENV, "0")
    assert cpu_kernels._load() is None


_BUILD_AFTER_BARRIER = """
import os, sys, time
from sgf_jax.models import ffi_build
source, cache, barrier = sys.argv[1:]
open(os.path.join(barrier, str(os.getpid())), "w").close()
deadline = time.monotonic() + 60
while len(os.listdir(barrier)) < 2:  # both processes here: their builds start together
    if time.monotonic() > deadline:
        sys.exit("the other process never came")
    time.sleep(0.01)
print("BUILT", ffi_build.build(source, cache))
"""


def _fake_compiler(folder, calls=None):
    """A compiler stand-in that answers --version, logs each run's pid to `calls` (then takes a
    second) and writes an empty file where -o points -> (its path, a source file to build)."""
    cxx = folder / "cxx"
    log = f"echo $$ >> {calls}\nsleep 1\n" if calls else ""
    cxx.write_text("#!/bin/sh\n[ \"$1\" = --version ] && echo 'fake 1.0' && exit 0\n" + log +
                   "for a in \"$@\"; do [ \"$prev\" = -o ] && : > \"$a\"; prev=$a; done\nexit 0\n")
    cxx.chmod(0o755)
    source = folder / "k.cc"
    source.write_text("// never compiled: the fake compiler only writes its output file\n")
    return cxx, source


def test_processes_building_the_same_library_at_once_compile_it_once(tmp_path):
    """The ranks of a node (or pytest's workers on a fresh machine) that need the kernels at the
    same moment: one process compiles them, the other waits for it and loads the same file
    (a fake compiler that logs its runs, so no real build)."""
    import subprocess
    import sys
    calls, barrier, cache = tmp_path / "calls", tmp_path / "barrier", tmp_path / "cache"
    barrier.mkdir()
    cxx, source = _fake_compiler(tmp_path, calls)
    env = {**os.environ, "CXX": str(cxx), "JAX_PLATFORMS": "cpu"}
    procs = [subprocess.Popen([sys.executable, "-c", _BUILD_AFTER_BARRIER, str(source), str(cache), str(barrier)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err for _, err in outs]
    built = {out.split("BUILT ")[1].strip() for out, _ in outs}
    assert len(built) == 1 and os.path.exists(built.pop())
    assert len(calls.read_text().split()) == 1  # one compiler run: the other process waited for it
    assert [p.name for p in cache.iterdir() if not p.name.endswith((".so", ".lock"))] == []


def test_a_filesystem_without_locks_still_builds(tmp_path, monkeypatch, caplog):
    """flock failing (ENOLCK: an NFS mount without its lock service) builds unlocked, saying so."""
    import errno
    import fcntl
    cxx, source = _fake_compiler(tmp_path)
    monkeypatch.setenv("CXX", str(cxx))

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    with caplog.at_level("INFO", logger=ffi_build.log.name):
        path = ffi_build.build(source, tmp_path / "cache")
    assert path.exists() and "without a lock" in caplog.text and "No locks available" in caplog.text


def test_load_waits_for_a_build_in_progress(monkeypatch, tmp_path):
    """A load() that comes while another thread builds the kernels waits for that build instead of
    starting another (and registering the targets twice), and both see the same kernels. (A fake
    build and registration: this process keeps the kernels it has registered.)"""
    import threading
    import time
    started, builds = threading.Event(), []

    def slow_build():
        builds.append(threading.current_thread().name)
        started.set()
        time.sleep(0.3)
        return tmp_path / "fake.so"

    class FakeLib:
        def sgf_conv3d_vector_width(self):
            return 8

    monkeypatch.setattr(cpu_kernels, "build", slow_build)
    monkeypatch.setattr(cpu_kernels.ffi_build, "register", lambda path, targets: FakeLib())
    monkeypatch.setattr(cpu_kernels, "_loaded", cpu_kernels._UNSET)
    monkeypatch.delenv(cpu_kernels.ENV, raising=False)
    thread = threading.Thread(target=cpu_kernels.load, name="first")
    thread.start()
    assert started.wait(10)
    got = cpu_kernels.load()
    thread.join(10)
    assert builds == ["first"] and got == cpu_kernels.Kernels(path=tmp_path / "fake.so", vector_width=8)
    assert cpu_kernels.load() is got and builds == ["first"]


_OTHER_WIDTH = """
import sys
import jax, jax.numpy as jnp, numpy as np
from sgf_jax.geometry.graph import mesh_graph
from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.models import conv3d as c3, cpu_kernels, ffi_build, graph_ops
path, width = sys.argv[1], int(sys.argv[2])
lib = ffi_build.register(path, cpu_kernels.TARGETS)
assert lib.sgf_conv3d_vector_width() == width
kernels = cpu_kernels.Kernels(path, width)
cpu_kernels.load = lambda: kernels  # sgf_jax's 'direct' and 'cpu_kernel' forms on this library
rng = np.random.default_rng(0)
randn = lambda *s: jnp.asarray(rng.standard_normal(s), jnp.float32)
worst = 0.0
for k, cin, cout in ((3, 16, 20), (5, 16, 20), (5, 3, 9)):  # Winograd F(2, 3), F(2, 5); direct (5^3)
    x, w, probe = randn(2, 6, 7, 6, cin), randn(k, k, k, cin, cout), randn(2, 6, 7, 6, cout)
    def grads(impl):
        f = lambda x, w: jnp.sum(c3.conv3d(x, w, 1, "SAME", impl) * probe)
        return (c3.conv3d(x, w, 1, "SAME", impl),) + jax.grad(f, argnums=(0, 1))(x, w)
    scale = 5.0 if (k, cin) == (5, 16) else 1.0  # F(2, 5) is held to RTOL_F25 = 5 RTOL
    for a, b in zip(jax.jit(lambda: grads("direct"))(), grads("xla")):
        worst = max(worst, float(jnp.abs(a - b).max() / jnp.abs(b).max()) / scale)
v, f = icosphere(1)
graph = mesh_graph(f, len(v))
tables = graph_ops.tables_of(graph)
x, kern, bias, probe = randn(2, len(v), 12), randn(3, 12, 20), randn(20), randn(2, len(v), 20)
def layer(impl):  # the ChebConv layer, its input and kernel gradients
    f = lambda x, kern: graph_ops.chebyshev_layer(x, kern, bias, graph.weights, tables, 2, impl)
    return jax.jit(lambda x, kern: (f(x, kern),) + jax.grad(lambda *a: jnp.sum(f(*a) * probe), (0, 1))(x, kern))(x, kern)
for a, b in zip(layer("cpu_kernel"), layer("gather")):
    worst = max(worst, float(jnp.abs(a - b).max() / jnp.abs(b).max()))
from sgf_jax.models.graformer import attention_core
q, k, v, probe = (randn(2, 2, 21, 12) for _ in range(4))  # N, c not multiples of either width
def attention(impl):  # with dropout: the same mask on both
    f = lambda q, k, v: attention_core(q, k, v, dropout=0.2, key=jax.random.PRNGKey(0), impl=impl)
    return jax.jit(lambda *a: (f(*a),) + jax.grad(lambda *a: jnp.sum(f(*a) * probe), (0, 1, 2))(*a))(q, k, v)
for a, b in zip(attention("cpu_kernel"), attention("xla")):
    worst = max(worst, float(jnp.abs(a - b).max() / jnp.abs(b).max()))
print("WORST", worst)
"""


def test_kernels_built_for_another_vector_width_compute_the_same(tmp_path):
    """-DSGF_JAX_VECTOR_WIDTH builds the kernels for a vector width the CPU lacks (16 on AVX2) or
    a narrower one (8 on AVX-512), as an artifact exported on another machine has its loader do:
    the Winograd and direct convolutions with their gradients, the ChebConv layer and the fused
    attention, equal XLA."""
    import subprocess
    import sys
    _kernels_or_skip()
    width = 8 if cpu_kernels.load().vector_width == 16 else 16
    path = ffi_build.build(cpu_kernels.SOURCE, tmp_path, {"SGF_JAX_VECTOR_WIDTH": width},
                           parts=cpu_kernels.build_parts())
    res = subprocess.run([sys.executable, "-c", _OTHER_WIDTH, str(path), str(width)], capture_output=True,
                         text=True, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert res.returncode == 0, res.stderr
    worst = float(res.stdout.split("WORST")[1])
    assert worst < RTOL, worst


def test_vector_width_override_is_passed_to_the_build_and_checked(tmp_path, monkeypatch):
    """$SGF_JAX_VECTOR_WIDTH picks the width the kernels are built for (a define of the build, so
    its own cache entry); a value the source can't build is refused, naming the variable."""
    seen = []
    monkeypatch.setattr(ffi_build, "build",
                        lambda source, cache, defines=None, parts=1: seen.append(defines) or tmp_path)
    monkeypatch.delenv(cpu_kernels.WIDTH_ENV, raising=False)
    cpu_kernels.build(tmp_path)
    monkeypatch.setenv(cpu_kernels.WIDTH_ENV, "8")
    cpu_kernels.build(tmp_path)
    assert seen == [None, {"SGF_JAX_VECTOR_WIDTH": 8}]
    monkeypatch.setenv(cpu_kernels.WIDTH_ENV, "32")
    with pytest.raises(ValueError, match="SGF_JAX_VECTOR_WIDTH='32'"):
        cpu_kernels.build(tmp_path)


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="impl"):
        c3.resolve_impl("cudnn")
    with pytest.raises(ValueError, match="channels"):
        c3.conv3d(jnp.ones((1, 4, 4, 4, 2)), jnp.ones((3, 3, 3, 3, 1)))
    with pytest.raises(ValueError, match=r"\(B,X,Y,Z,C\)"):
        c3.conv3d(jnp.ones((4, 4, 4, 2)), jnp.ones((3, 3, 3, 2, 1)))
    with pytest.raises(ValueError, match="kernel_size == strides"):
        c3.conv_transpose3d(jnp.ones((1, 2, 2, 2, 1)), jnp.ones((3, 3, 3, 1, 1)), 2)


def test_direct_kernel_gradient_is_bitwise_reproducible():
    """The C++ kernel gradient sums fixed shares of the rows (one per worker) in a fixed order:
    the same bits in every run, whichever thread takes which share."""
    _kernels_or_skip()
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=(2, 12, 12, 12, 8)).astype(np.float32))  # 288 rows: 2 shares
    k = jnp.asarray(rng.normal(size=(3, 3, 3, 8, 16)).astype(np.float32))
    grad = jax.jit(jax.grad(lambda k: jnp.sum(jnp.sin(c3.conv3d(x, k, 1, "SAME", "direct")))))
    with c3.without_winograd():
        assert cpu_kernels.WGRAD_TARGET in grad.lower(k).compile().as_text()
        first = np.asarray(grad(k))
        for _ in range(3):
            np.testing.assert_array_equal(np.asarray(grad(k)), first)


@pytest.mark.parametrize("winograd", [True, False])
@pytest.mark.parametrize("shape", [(0, 6, 6, 6), (2, 0, 6, 6)])
def test_direct_kernels_take_an_empty_batch_or_grid(shape, winograd):
    """No rows or tiles to divide among the workers: the kernel gradient is zeros (both Winograd
    schedules and the direct kernel; they divided by zero, a SIGFPE that killed the process)."""
    _kernels_or_skip()
    cases = [(3, 16, 16), (5, 16, 16), (3, 80, 72)] if winograd else [(3, 4, 4), (1, 4, 9)]
    for k, cin, cout in cases:
        x, w = jnp.zeros(shape + (cin,)), _randn(k, (k, k, k, cin, cout))
        fn = jax.jit(lambda x, w: _grads(lambda a, b: c3.conv3d(a, b, 1, "SAME", "direct"), x, w))
        with contextlib.nullcontext() if winograd else c3.without_winograd():
            text = fn.lower(x, w).compile().as_text()
            y, gx, gw = fn(x, w)
        assert (cpu_kernels.WINOGRAD_WGRAD_TARGET if winograd else cpu_kernels.WGRAD_TARGET) in text
        assert y.shape == shape + (cout,) and gx.shape == x.shape
        np.testing.assert_array_equal(gw, np.zeros(w.shape, np.float32))


# (batch, spatial, Cout, kernel, density, padding): the one-channel convolutions with mostly zero
# inputs (PoseNet's first, on the voxelised depth) run over the nonzeros (cpu_conv3d.cc); output
# channels with a vector tail, rows of explicit padding, no nonzeros at all, and more nonzeros than
# the sparse path takes (an eighth of the outputs: the dense kernels)
SPARSE_CASES = [
    (2, (9, 8, 10), 16, 7, 0.03, "SAME"),
    (1, (12, 11, 12), 20, 3, 0.1, "SAME"),
    (3, (6, 7, 5), 8, 5, 0.05, ((1, 2), (0, 3), (2, 2))),
    (1, (10, 10, 10), 16, 7, 0.0, "SAME"),
    (1, (8, 8, 8), 16, 7, 0.5, "SAME"),
]


@pytest.mark.parametrize("b,shape,cout,k,density,pads", SPARSE_CASES)
def test_one_channel_sparse_input_matches_xla(b, shape, cout, k, density, pads):
    _kernels_or_skip()
    rng = np.random.default_rng(k)
    x = ((rng.random((b,) + shape + (1,)) < density) * rng.normal(size=(b,) + shape + (1,))).astype(np.float32)
    x, w = jnp.asarray(x), _randn(cout, (k, k, k, 1, cout))
    fn = lambda i: jax.jit(lambda x, w: _grads(lambda a, b: c3.conv3d(a, b, 1, pads, i), x, w))
    assert cpu_kernels.CONV_TARGET in fn("direct").lower(x, w).compile().as_text()
    got = fn("direct")(x, w)
    for g, r in zip(got, fn("xla")(x, w)):
        _close(g, r)
    # the kernel gradient's partials are added in share order: the same bits every run
    np.testing.assert_array_equal(fn("direct")(x, w)[2], got[2])
