"""GraFormer self-attention: layouts, blocked attention, the fused C++ kernel (CPU) and the Pallas
flash-attention kernels (GPU).

    python benchmarks/attention.py [--nodes 3340,2562,778] [--batch 1] [--heads 4] [--channels 32]
                                   [--dropout 0.0] [--reps 5] [--block 1024] [--forms ...] [--dtype ...]
    python benchmarks/attention.py --nodes 942,780,162 --batch 4 --channels 16 --dropout 0.1   # tiny config
    python benchmarks/attention.py --nodes 3342,2562 --batch 32 --dtype bfloat16 --dropout 0.1 \
        --forms xla,blocked,pallas                                      # GPU: the paper's stage 2

softmax(q k^T / sqrt(c)) v per head, float32 (or --dtype), jit; fwd and fwd+bwd (gradients w.r.t.
q, k, v of sum(out * g) for a fixed random g, i.e. one vjp). Forms:
  token-major: contracts the (B, N, h, c) projections in place (sgf_jax before session 2);
  heads-major: transposes them to (B, h, N, c) first (session 2);
  xla:         graformer.attention_core's XLA form, unblocked (with --dropout: its dropout);
  blocked:     the same, query rows in blocks of --block, each block recomputed in the backward;
  kernel:      graformer.attention_core on the fused C++ kernel (attention_ops; what 'auto' runs
               on one CPU device): one block of query rows in cache at a time, no N^2 array.
  pallas:      graformer.attention_core on the Pallas flash-attention kernels (attention_pallas,
               attention_impl 'pallas'; GPU only here: left out elsewhere, where they would run
               in Pallas' interpreter); the same dropout mask as 'xla' for the same key.
               --pallas-tiles adds 'pallas@<tiles>' forms: the kernels at other tilings.
token-major and heads-major have no dropout (left out when --dropout > 0). Ratios are against
'xla' measured in the same run; forms are timed in turns. Printed too: agreement with 'xla' (the
kernel drops the same elements for the same key; 'blocked' draws each block's mask from a key of
its own, so with dropout it differs) and XLA's temporary memory of each compiled
fwd+bwd (memory_analysis; the kernel's own buffers, O(threads x rows x N), are not in it).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np


def token_major(q, k, v):
    c = q.shape[-1]
    p = jax.nn.softmax(jnp.einsum("bqhc,bkhc->bhqk", q, k) / np.float32(np.sqrt(c)), axis=-1)
    return jnp.einsum("bhqk,bkhc->bqhc", p, v)


def heads_major(q, k, v):
    c = q.shape[-1]
    q, k, v = (t.transpose(0, 2, 1, 3) for t in (q, k, v))
    p = jax.nn.softmax(jnp.einsum("bhqc,bhkc->bhqk", q, k) / np.float32(np.sqrt(c)), axis=-1)
    return jnp.einsum("bhqk,bhkc->bhqc", p, v).transpose(0, 2, 1, 3)


def core(impl, block, dropout, key):
    from sgf_jax.models.graformer import attention_core

    def f(q, k, v):
        q, k, v = (t.transpose(0, 2, 1, 3) for t in (q, k, v))
        return attention_core(q, k, v, dropout=dropout, key=key if dropout else None, block=block,
                              impl=impl).transpose(0, 2, 1, 3)
    return f


def pallas_tiled(tiles, dropout, key):
    """The Pallas kernels at another tiling (attention_pallas.Tiles), as attention_core calls them."""
    from sgf_jax.models import attention_pallas
    from sgf_jax.models.graformer import dropout_threshold, mask_words
    threshold, keep = dropout_threshold(dropout) if dropout else (0, 1.0)

    def f(q, k, v):
        q, k, v = (t.transpose(0, 2, 1, 3) for t in (q, k, v))
        return attention_pallas.attention(q, k, v, scale=q.shape[-1] ** -0.5, words=mask_words(key),
                                          threshold=threshold, keep_scale=keep,
                                          tiles=attention_pallas.Tiles.parse(tiles)).transpose(0, 2, 1, 3)
    return f


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nodes", default="3340,2562,778")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--channels", type=int, default=32, help="per head (the paper: 128 / 4 heads)")
    ap.add_argument("--dropout", type=float, default=0.0, help="on the probabilities (xla, blocked, kernel)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--block", type=int, default=1024, help="query rows per block of 'blocked'")
    ap.add_argument("--forms", default="token-major,heads-major,xla,blocked,kernel,pallas")
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--pallas-tiles", default="",
                    help="with 'pallas' in --forms, more tilings of the kernels to time, ';'-separated "
                         "'block_q,block_k[,num_warps[,num_stages]]' (attention_pallas.Tiles), e.g. "
                         "'128,64;64,128;128,128,8'")
    args = ap.parse_args()
    import sgf_jax  # noqa: F401  (the XLA:CPU flags, as in every sgf_jax run)
    from sgf_jax.models import cpu_kernels
    print(f"jax {jax.__version__} backend {jax.default_backend()}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start; batch {args.batch}, {args.heads} heads x "
          f"{args.channels}, {args.dtype}, dropout {args.dropout}; median of {args.reps}")
    key = jax.random.PRNGKey(5)
    all_forms = {"token-major": token_major, "heads-major": heads_major,
                 "xla": core("xla", 0, args.dropout, key), "blocked": core("xla", args.block, args.dropout, key),
                 "kernel": core("cpu_kernel", 0, args.dropout, key), "pallas": core("pallas", 0, args.dropout, key)}
    names = [f for f in args.forms.split(",") if not (args.dropout and f in ("token-major", "heads-major"))]
    if "pallas" in names and args.pallas_tiles:
        for t in args.pallas_tiles.split(";"):
            all_forms[f"pallas@{t}"] = pallas_tiled(t, args.dropout, key)
            names.insert(names.index("pallas") + 1, f"pallas@{t}")
    if "kernel" in names and not cpu_kernels.usable(args.dtype):
        print(f"  (the C++ kernels are not in use here for {args.dtype}: 'kernel' left out)")
        names.remove("kernel")
    if "pallas" in names and jax.default_backend() != "gpu":
        print("  (no GPU: 'pallas' would run in Pallas' interpreter, left out)")
        names = [n for n in names if not n.startswith("pallas")]
    rng = np.random.default_rng(0)
    for n in (int(s) for s in args.nodes.split(",")):
        shape = (args.batch, n, args.heads, args.channels)
        q, k, v, g = (jnp.asarray(rng.standard_normal(shape, np.float32), args.dtype) for _ in range(4))
        fns, mem, outs = {}, {}, {}
        for name in names:
            f = all_forms[name]
            fwd = jax.jit(lambda q, k, v, g, f=f: f(q, k, v))
            # g an argument, not a closed-over constant (XLA would fold a 27 MB constant at B = 32)
            bwd = jax.jit(jax.grad(lambda q, k, v, g, f=f: jnp.sum((f(q, k, v) * g).astype(jnp.float32)),
                                   argnums=(0, 1, 2)))
            mem[name] = bwd.lower(q, k, v, g).compile().memory_analysis().temp_size_in_bytes / 2**20
            outs[name] = (fwd(q, k, v, g), bwd(q, k, v, g))  # compiles, warms up
            fns[name, "fwd"], fns[name, "bwd"] = fwd, bwd
        times = {key_: [] for key_ in fns}
        for _ in range(args.reps):  # in turns: a shared machine's load hits every form alike
            for key_, fn in fns.items():
                t = time.perf_counter()
                jax.block_until_ready(fn(q, k, v, g))
                times[key_].append(time.perf_counter() - t)
        med = {key_: statistics.median(ts) * 1e3 for key_, ts in times.items()}
        print(f"N {n:5d}")
        for name in names:
            line = (f"  {name:16s} fwd {med[name, 'fwd']:8.1f} ms   fwd+bwd {med[name, 'bwd']:8.1f} ms   "
                    f"fwd+bwd temp memory {mem[name]:8.1f} MiB")
            if "xla" in names and name != "xla":
                (o0, g0), (o1, g1) = outs["xla"], outs[name]
                f32 = lambda a: a.astype(jnp.float32)
                rel = max(float(jnp.abs(f32(a) - f32(b)).max() / jnp.abs(f32(a)).max())
                          for a, b in zip((o0,) + g0, (o1,) + g1))
                other = " (other masks: a key per block)" if name == "blocked" and args.dropout and n > args.block else ""
                line += (f"   vs xla: {med['xla', 'fwd'] / med[name, 'fwd']:5.2f}x / "
                         f"{med['xla', 'bwd'] / med[name, 'bwd']:5.2f}x faster, max rel diff {rel:.1e}{other}")
            print(line, flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
