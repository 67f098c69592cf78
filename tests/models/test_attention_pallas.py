"""The GPU flash-attention kernels (attention_pallas), run in Pallas' interpreter on this CPU,
against graformer.attention_core's XLA form; and their lowering for CUDA (Triton calls, no N^2 array)."""
import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sgf_jax.geometry.icosphere import icosphere
from sgf_jax.models import attention_ops, attention_pallas, cpu_kernels
from sgf_jax.models.graformer import GraFormerConfig, attention_core, dropout_threshold, mask_words
from tests.models.kernels import assert_attention_equals_xla, attention_value_and_grads, qkvg


@pytest.mark.parametrize("shape, dropout", [
    ((2, 2, 100, 16), 0.0),  # N not a multiple of the block: padded keys masked, padded rows dropped
    ((1, 2, 70, 32), 0.3),   # dropout: the same mask as XLA's form for the same key
    ((1, 1, 9, 16), 0.5),    # fewer rows than one block
])
def test_pallas_equals_xla_values_and_gradients(shape, dropout):
    assert_attention_equals_xla("pallas", shape, dropout)


@pytest.mark.parametrize("tiles", ["16,32", "32,16,8,3"])
def test_pallas_tilings_agree(tiles):
    """Other query / key tile sizes (the forward and dQ loop over key tiles, dK / dV over query
    tiles; N padded to the larger): XLA's values and gradients, the same dropout mask."""
    q, k, v, g = qkvg((1, 2, 50, 16), seed=4)
    key = jax.random.PRNGKey(2)
    threshold, keep = dropout_threshold(0.2)
    o_ref, g_ref = attention_value_and_grads("xla", q, k, v, g, 0.2, key)

    def loss(q, k, v):
        o = attention_pallas.attention(q, k, v, scale=16 ** -0.5, words=mask_words(key), threshold=threshold,
                                       keep_scale=keep, tiles=attention_pallas.Tiles.parse(tiles))
        return jnp.sum(o * g), o
    (_, o), grads = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))(q, k, v)
    np.testing.assert_allclose(o, o_ref, rtol=1e-5, atol=1e-5 * float(jnp.abs(o_ref).max()))
    for a, b in zip(grads, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5 * float(jnp.abs(b).max()))
    with pytest.raises(ValueError, match="block_k must be a power of two"):
        attention_pallas.Tiles(64, 48)


def test_pallas_bfloat16_stays_within_bfloat16_rounding_of_xla():
    q, k, v, g = qkvg((1, 2, 80, 16), seed=3, dtype=jnp.bfloat16)
    key = jax.random.PRNGKey(5)
    o_ref, g_ref = attention_value_and_grads("xla", q, k, v, g, 0.1, key)
    o, grads = attention_value_and_grads("pallas", q, k, v, g, 0.1, key)
    assert o.dtype == jnp.bfloat16 and all(d.dtype == jnp.bfloat16 for d in grads)
    f32 = lambda a: np.asarray(a, np.float32)
    # the XLA form rounds the probabilities to bfloat16 after normalising, the kernels before:
    # a few bfloat16 steps (2^-8 each) of the largest value apart
    np.testing.assert_allclose(f32(o), f32(o_ref), atol=0.02 * float(jnp.abs(f32(o_ref)).max()))
    for a, b in zip(grads, g_ref):
        np.testing.assert_allclose(f32(a), f32(b), atol=0.03 * float(np.abs(f32(b)).max()))


def test_pallas_is_refused_where_it_cannot_run_and_never_exported():
    q = jnp.ones((1, 2, 20, 24))
    with pytest.raises(ValueError, match="'pallas' can't run here: the head size 24"):
        attention_core(q, q, q, impl="pallas")
    big = jax.ShapeDtypeStruct((8, 4, 12000, 16), jnp.float32)  # B h N^2 > 2^32: no dropout counter
    with pytest.raises(ValueError, match="2\\^32"):
        attention_ops.form("pallas", big, 6554)
    assert attention_ops.form("pallas", big, 0) == "pallas"
    assert attention_ops.form("auto", jax.ShapeDtypeStruct((1, 2, 20, 16), jnp.bfloat16), 0) == "xla"
    with cpu_kernels.portable():
        assert attention_ops.form("pallas", q, 0) == "xla"


def _lower_for_cuda(trace) -> str:
    try:
        return cpu_kernels.lower_for_gpu(trace).as_text()
    except RuntimeError as e:
        if "takes no abstract one" not in str(e):
            raise
        pytest.skip(str(e))


def test_pallas_lowers_for_cuda_to_triton_with_no_n_squared_array():
    """The paper config's largest attention (batch 32, 4 heads, N = 3342, c = 32, bfloat16, dropout
    0.1), forward and backward, lowered for CUDA on this CPU: three Triton kernels, and no array
    larger than the (padded) q, k, v (XLA's form holds (B, h, block, N) ones, 32x larger here).
    Compiling it needs a GPU."""
    b, h, n, c = 32, 4, 3342, 32
    threshold, keep = dropout_threshold(0.1)
    spec = jax.ShapeDtypeStruct((b, h, n, c), jnp.bfloat16)

    def loss(q, k, v, words):
        o = attention_pallas.attention(q, k, v, scale=c ** -0.5, words=words, threshold=threshold,
                                       keep_scale=keep, interpret=False)
        return jnp.sum(o.astype(jnp.float32))
    text = _lower_for_cuda(lambda: jax.jit(jax.grad(loss, argnums=(0, 1, 2))).trace(
        spec, spec, spec, jax.ShapeDtypeStruct((2,), jnp.uint32)))
    targets = re.findall(r'call_target_name = "([^"]+)"', text) + re.findall(r"custom_call @([\w$.]+)", text)
    assert targets.count("__gpu$xla.gpu.triton") == 3, targets
    sizes = [np.prod([int(d) for d in s.split("x")]) for s in re.findall(r"tensor<([0-9x]+)x(?:bf16|f32|f16)>", text)]
    assert max(sizes) <= b * h * attention_pallas.DEFAULT_TILES.padded(n) * c, max(sizes)  # q, k, v, o padded


def test_the_network_traced_for_a_gpu_lowers_for_cuda_without_cpu_kernels():
    """cpu_kernels.lower_for_gpu: the whole HandObjectNet (tiny, bfloat16, attention 'pallas',
    training mode with dropout), its parameter gradient lowered for CUDA on this CPU host, holds
    no call into the C++ CPU kernels, its convolutions run in bfloat16 (cuDNN's native form), and
    its attention is Triton kernels. The same trace without the context takes the CPU kernels."""
    import jax.numpy as jnp
    from sgf_jax.models.pipeline import HandObjectNet, HandObjectNetConfig, init
    from sgf_jax.models.posenet import PoseNetConfig
    from sgf_jax.models.shape_graformer import ShapeGraFormerConfig
    from sgf_jax.models.voxelnet import VoxelNetConfig

    hv, hf = icosphere(1)
    gcfg = GraFormerConfig(hidden=32, num_layers=1, num_heads=2, attention_impl="pallas", dtype="bfloat16")
    cfg = HandObjectNetConfig(
        PoseNetConfig(grid=8, width=0.25, dtype="bfloat16"), VoxelNetConfig(grid=4, width=0.25, dtype="bfloat16"),
        ShapeGraFormerConfig(grid=4, graformer=gcfg, fv_features=8, shape_features=8, shape_width=2,
                             dtype="bfloat16"))
    reg = np.zeros((21, len(hv)), np.float32)
    reg[np.arange(21), np.arange(21)] = 1.0
    model = HandObjectNet(cfg, hv * 80.0, hf, hv, hf, reg)
    batch = {"vd_pose": jnp.zeros((2, 8, 8, 8, 1)), "vd_shape": jnp.zeros((2, 4, 4, 4, 1))}
    variables = jax.eval_shape(lambda r: init(model, r, batch), jax.random.key(0))

    def loss(params, rest):
        out, _ = model.apply({"params": params, **rest}, batch, train=True, stage="shape",
                             rngs={"dropout": jax.random.key(1)}, mutable=["batch_stats"])
        return sum(jnp.sum(v.astype(jnp.float32)) for v in jax.tree.leaves(out))

    params = variables["params"]
    rest = {k: v for k, v in variables.items() if k != "params"}
    text = _lower_for_cuda(lambda: jax.jit(jax.grad(loss)).trace(params, rest))
    targets = set(re.findall(r'call_target_name = "([^"]+)"', text) + re.findall(r"custom_call @([\w$.]+)", text))
    assert not any(t.startswith("sgf_") for t in targets), targets
    assert "__gpu$xla.gpu.triton" in targets
    convs = re.findall(r"stablehlo\.convolution.*-> tensor<[0-9x]+x(\w+)>", text)
    assert convs and set(convs) == {"bf16"}, set(convs)
    if cpu_kernels.load() is not None:  # outside the context this host's trace takes its kernels
        f32 = HandObjectNet(dataclasses.replace(cfg, posenet=dataclasses.replace(cfg.posenet, dtype="float32")),
                            hv * 80.0, hf, hv, hf, reg)
        cpu_text = jax.jit(lambda v: f32.apply(v, batch, stage="pose")).lower(variables).as_text()
        assert cpu_kernels.CONV_TARGET in cpu_text or cpu_kernels.WINOGRAD_TARGET in cpu_text


_TWO_DEVICES = r"""
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P
from sgf_jax.models.graformer import attention_core
assert jax.device_count() == 2
keys = jax.random.split(jax.random.PRNGKey(7), 4)
q, k, v, g = (2.0 * jax.random.normal(kk, (4, 2, 70, 16)) for kk in keys)
key = jax.random.PRNGKey(11)

def value_and_grads(impl, *args):
    def loss(q, k, v):
        o = attention_core(q, k, v, dropout=0.3, key=key, impl=impl)
        return jnp.sum(o * g), o
    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))(*args)

(_, o_ref), g_ref = value_and_grads("xla", q, k, v)
batch = NamedSharding(jax.make_mesh((2,), ("data",), axis_types=(jax.sharding.AxisType.Auto,)), P("data"))
(_, o), grads = value_and_grads("pallas", *(jax.device_put(t, batch) for t in (q, k, v)))
assert o.sharding.is_equivalent_to(batch, o.ndim), o.sharding
errs = [float(jnp.abs(a - b).max() / jnp.abs(b).max()) for a, b in zip((o,) + grads, (o_ref,) + g_ref)]
assert max(errs) < 1e-5, errs
try:
    attention_core(q[:3], k[:3], v[:3], impl="pallas")
except ValueError as e:
    assert "not a multiple of the 2 devices" in str(e), e
else:
    raise AssertionError("a batch of 3 on 2 devices was not refused")
print("OK", max(errs))
"""


def test_pallas_on_two_devices_splits_the_batch_and_keeps_the_one_device_mask():
    """Two CPU devices (a subprocess): the kernels run per shard of the batch under shard_map and
    give XLA's values and gradients with the same dropout mask; a batch the devices don't divide
    is refused."""
    import os
    import subprocess
    import sys
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    r = subprocess.run([sys.executable, "-c", _TWO_DEVICES], env=env, cwd=root, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0 and "OK" in r.stdout, r.stdout + r.stderr
