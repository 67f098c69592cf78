"""GraFormer self-attention on CPU: layouts, and blocked attention's time and memory.

    python benchmarks/attention.py [--nodes 3340,2562,778] [--batch 1] [--reps 5] [--block 1024]

The two attention matmuls (Q K^T and P V) with softmax, d = 128, 4 heads, float32, jit; fwd and
fwd+bwd (gradients w.r.t. q, k, v). 'token-major' contracts the (B, N, h, c) projections in place
(sgf_jax before session 2); 'heads-major' transposes them to (B, h, N, c) first (session 2);
'blocked' is models/graformer.attention_core as MultiHeadAttention runs it now: heads-major, query
rows in blocks of --block, each block recomputed in the backward. Medians, ratios in the same run,
agreement, and XLA's temporary memory of each compiled fwd+bwd (memory_analysis) printed.
"""
from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

from _timing import median_ms


def token_major(q, k, v):
    c = q.shape[-1]
    p = jax.nn.softmax(jnp.einsum("bqhc,bkhc->bhqk", q, k) / np.float32(np.sqrt(c)), axis=-1)
    return jnp.einsum("bhqk,bkhc->bqhc", p, v)


def heads_major(q, k, v):
    c = q.shape[-1]
    q, k, v = (t.transpose(0, 2, 1, 3) for t in (q, k, v))
    p = jax.nn.softmax(jnp.einsum("bhqc,bhkc->bhqk", q, k) / np.float32(np.sqrt(c)), axis=-1)
    return jnp.einsum("bhqk,bhkc->bhqc", p, v).transpose(0, 2, 1, 3)


def blocked(q, k, v, block):
    from sgf_jax.models.graformer import attention_core
    q, k, v = (t.transpose(0, 2, 1, 3) for t in (q, k, v))
    return attention_core(q, k, v, block=block).transpose(0, 2, 1, 3)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nodes", default="3340,2562,778")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--block", type=int, default=1024, help="query rows per block of 'blocked'")
    args = ap.parse_args()
    import sgf_jax  # noqa: F401  (the XLA:CPU flags, as in every sgf_jax run)
    print(f"jax {jax.__version__} backend {jax.default_backend()}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start; batch {args.batch}, 4 heads x 32")
    rng = np.random.default_rng(0)
    for n in (int(s) for s in args.nodes.split(",")):
        q, k, v = (jnp.asarray(rng.standard_normal((args.batch, n, 4, 32), np.float32)) for _ in range(3))
        res, mem = {}, {}
        forms = (("token-major", token_major), ("heads-major", heads_major),
                 ("blocked", lambda q, k, v: blocked(q, k, v, args.block)))
        for name, f in forms:
            grad = jax.jit(jax.grad(lambda q, k, v, f=f: jnp.sum(f(q, k, v) ** 2), argnums=(0, 1, 2)))
            mem[name] = grad.lower(q, k, v).compile().memory_analysis().temp_size_in_bytes / 2**20
            res[name] = (median_ms(jax.jit(f), (q, k, v), args.reps), median_ms(grad, (q, k, v), args.reps))
        diff = float(jnp.abs(token_major(q, k, v) - heads_major(q, k, v)).max())
        diff_b = float(jnp.abs(blocked(q, k, v, args.block) - heads_major(q, k, v)).max())
        (tf, tb), (hf, hb), (bf, bb) = res["token-major"], res["heads-major"], res["blocked"]
        print(f"N {n:5d}  token-major fwd {tf:7.1f} ms fwd+bwd {tb:7.1f} ms   heads-major fwd {hf:7.1f} ms "
              f"fwd+bwd {hb:7.1f} ms   {tf / hf:4.2f}x / {tb / hb:4.2f}x   max diff {diff:.1e}", flush=True)
        print(f"         blocked({args.block}) fwd {bf:7.1f} ms fwd+bwd {bb:7.1f} ms ({hb / bb:4.2f}x vs heads-major)"
              f"   fwd+bwd temp memory: heads-major {mem['heads-major']:8.1f} MiB, blocked "
              f"{mem['blocked']:8.1f} MiB ({mem['heads-major'] / max(mem['blocked'], 1e-9):4.1f}x less)   "
              f"max diff {diff_b:.1e}", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
