"""What bounds the paper config's train steps on a GPU, from their CUDA lowering, on any host.

    python benchmarks/gpu_roofline.py                       # paper config, batch 32, bfloat16, H100
    python benchmarks/gpu_roofline.py --stages shape --attention xla,pallas --top 8
    python benchmarks/gpu_roofline.py --peak-tflops 312 --bandwidth 2.0   # A100 SXM
    python benchmarks/gpu_roofline.py --compile --dump /tmp/hlo          # + XLA's GPU compiler, no GPU
    python benchmarks/gpu_roofline.py --compile --tiles "128,64;64,128,8" # Pallas tilings vs shared memory

No GPU needed: each step (the training loop's jitted, donated step, benchmarks/train_step.py's
build_step, on abstract shapes) is traced as on a GPU (cpu_kernels.lower_for_gpu: no C++ CPU kernel,
convolutions in XLA's native form, i.e. cuDNN; attention in the form --attention names) and
lowered for CUDA (for an abstract H100 where jax's Pallas asks for a GPU). From the StableHLO it counts every convolution, dot_general and Pallas
attention kernel (the matmul-class ops: the FLOPs an MFU figure counts): FLOPs from the shapes,
and the bytes of their operands and results, the least memory traffic each op can have. A roofline
time per op, max(FLOPs / peak, bytes / bandwidth), summed over those ops only (everything else -
BatchNorm, activations, the optimiser - counted as free) gives the least time the step can take,
so model FLOPs / (that time x peak) is a ceiling on its MFU, not a forecast: cuDNN and cuBLAS run
below peak, and the elementwise passes between the convolutions cost real time.

--hlo FILE[.gz] reads an optimised module instead (XLA's after_optimizations text, as
gpu_paper_step.py --dump-hlo keeps from a device run): every kernel XLA launches per step - each
instruction of the entry computation and of while bodies (times their known trip counts), but
no-ops (parameters, tuples, bitcasts, constants) - with the bytes of its operands and results,
by kind (fusion kind, custom-call target, op): with XLA's own fusion decisions, the least memory
traffic of the whole step, elementwise passes included, and the number of kernel launches.

--compile also compiles each step, as the config runs it, with XLA's GPU compiler for the GPU
of --target-config (default gpu_targets/h100_sxm.txtpb) on this host, without a GPU: a
compile-only CUDA device (jax.experimental.topologies; needs jax's CUDA plugin,
`pip install 'jax[cuda13]==<jax's version>'`, whose backend is never started). Its optimised
module is the one the device would run but for autotuning (cuDNN / GEMM algorithms at their
defaults): XLA's own layouts and fusions, so every kernel and its traffic, as with --hlo, plus
XLA's memory analysis; the ceiling then adds the non-matmul kernels' bytes / bandwidth to the
matmul-class roofline. Triton compiles the Pallas kernels there too: --tiles checks tilings
against the GPU's shared memory.

XLA's attention form is lowered unblocked (attention_block=0): the blocked form, what the config
runs, does the same products inside lax.map loops (whose bodies the text holds once) plus a
recompute of the forward products, so its bound is higher still. Model FLOPs are those of this
unblocked lowering (the Pallas kernels' own products counted at the real node count), as
benchmarks/train_step.py counts them for gpu_paper_step.py's MFU.
"""
from __future__ import annotations

import argparse
import collections
import copy
import math
import pathlib
import re
import time

import jax
import numpy as np

from sgf_jax import config as config_lib
from sgf_jax.models import cpu_kernels
from train_step import build_step

_BYTES = {"bf16": 2, "f16": 2, "f32": 4, "f64": 8, "i32": 4, "ui32": 4, "i8": 1, "ui8": 1, "i1": 1}


def _shape(t: str):
    *dims, dt = t.split("x")
    return [int(d) for d in dims], dt


def _nbytes(types) -> float:
    total = 0.0
    for t in types:
        dims, dt = _shape(t)
        total += math.prod(dims) * _BYTES.get(dt, 4)
    return total


_CONV = re.compile(r"stablehlo\.convolution\(.*?dim_numbers = \[[^\]]*\]x\[([^\]]*)\]->\[[^\]]*\], "
                   r"window = \{([^}]*)\}.*?: \(tensor<([^>]*)>, tensor<([^>]*)>\) -> tensor<([^>]*)>")
_DOT = re.compile(r"stablehlo\.dot_general .*?batching_dims = \[([^\]]*)\] x \[[^\]]*\], contracting_dims = "
                  r"\[([^\]]*)\] x \[[^\]]*\].*?: \(tensor<([^>]*)>, tensor<([^>]*)>\) -> tensor<([^>]*)>")
_DOT_NB = re.compile(r"stablehlo\.dot_general .*?contracting_dims = \[([^\]]*)\] x \[[^\]]*\].*?: "
                     r"\(tensor<([^>]*)>, tensor<([^>]*)>\) -> tensor<([^>]*)>")
_TRITON = re.compile(r'xla\.gpu\.triton.*?name = "sgf_attention_(fwd|dkdv|dq)".*?\} : \(([^)]*)\) -> (.*)$')
# products per attention kernel, in units of BH * N^2 * c multiply-adds x 2, as run: QK^T and PV
# forward; QK^T, dO V^T, P^T dO, dS^T Q for dK / dV; QK^T, dO V^T, dS K for dQ. The model's (XLA's
# form: 2 forward, dO V^T, P^T dO, dS^T Q, dS K backward) leave out the recomputed ones.
_ATTN_PRODUCTS = {"fwd": 2, "dkdv": 4, "dq": 3}
_ATTN_MODEL = {"fwd": 2, "dkdv": 3, "dq": 1}


def matmul_ops(text: str, nodes: dict[int, int]):
    """[(kind, flops, bytes, signature)] of the module's convolutions, dot_generals and Pallas
    attention kernels. nodes: padded node count -> real node count (for the kernels' model FLOPs)."""
    ops = []
    for line in text.splitlines():
        if "stablehlo.convolution" in line:
            m = _CONV.search(line)
            rlabels, window, lhs, rhs, out = m.groups()
            rlab = [x.strip() for x in rlabels.split(",")]
            rdims, _ = _shape(rhs)
            odims, _ = _shape(out)
            spatial = math.prod(d for d, lab in zip(rdims, rlab) if lab not in ("i", "o"))
            dil = re.search(r"lhs_dilate = \[([^\]]*)\]", window)
            zeros = math.prod(int(x) for x in dil.group(1).split(",")) if dil else 1
            flops = 2.0 * math.prod(odims) * spatial * rdims[rlab.index("i")] / zeros
            ops.append(("conv", flops, flops, _nbytes((lhs, rhs, out)), f"{lhs} * {rhs} -> {out}"))
        elif "stablehlo.dot_general" in line:
            m = _DOT.search(line)
            if m:
                _, contract, lhs, rhs, out = m.groups()
            else:
                m = _DOT_NB.search(line)
                contract, lhs, rhs, out = m.groups()
            ldims, _ = _shape(lhs)
            k = math.prod(ldims[int(i)] for i in contract.split(",") if i.strip())
            flops = 2.0 * math.prod(_shape(out)[0]) * k
            # XLA's attention products: an (N, N) scores / probabilities operand or result
            square = any(len(d) >= 3 and d[-1] == d[-2] > 64 for d in (ldims, _shape(rhs)[0], _shape(out)[0]))
            kind = "attention" if square else "dot"
            ops.append((kind, flops, flops, _nbytes((lhs, rhs, out)), f"{lhs} * {rhs} -> {out}"))
        elif "xla.gpu.triton" in line:
            m = _TRITON.search(line)
            if not m:
                continue
            which, operands, results = m.groups()
            types = re.findall(r"tensor<([^>]*)>", operands) + re.findall(r"tensor<([^>]*)>", results)
            (bh, npad, c), _ = _shape(types[0])
            n = nodes.get(npad, npad)
            unit = 2.0 * bh * c
            ops.append(("attention", unit * _ATTN_PRODUCTS[which] * npad * npad,
                        unit * _ATTN_MODEL[which] * n * n, _nbytes(types),
                        f"pallas {which} {types[0]}"))
    return ops


_FREE = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id",
         "replica-id", "opt-barrier", "add-dependency"}
_SHAPE = re.compile(r"\b(pred|s8|s16|s32|s64|u8|u16|u32|u64|f16|bf16|f32|f64|c64)\[([0-9,]*)\]")
_ELEM = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4,
         "f32": 4, "s64": 8, "u64": 8, "f64": 8, "c64": 8}
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=\s*(.*?)\s([\w\-]+)\((.*)$")


def _shape_bytes(text: str) -> float:
    return float(sum(_ELEM[dt] * math.prod(int(d) for d in dims.split(",") if d)
                     for dt, dims in _SHAPE.findall(text)))


def hlo_kernels(text: str):
    """[(kind, bytes, name)] of the kernels an optimised HLO module runs per execution: the entry
    computation's instructions and, recursively, while bodies' (times known_trip_count), no-ops
    left out; bytes = operands + results (the least traffic of a kernel that reads its inputs once)."""
    comps, cur, entry = {}, None, None
    for line in text.splitlines():
        head = re.match(r"^(ENTRY\s+)?%([\w.\-]+)\s.*\{\s*$", line)
        if head:
            cur = head.group(2)
            comps[cur] = []
            entry = cur if head.group(1) else entry
        elif line.startswith("}"):
            cur = None
        elif cur is not None:
            comps[cur].append(line)

    def walk(name, times):
        shapes, out = {}, []
        for line in comps.get(name, ()):
            m = _INSTR.match(line)
            if not m:
                continue
            iname, shape, op, rest = m.groups()
            shapes[iname] = _shape_bytes(shape)
            if op in _FREE:
                continue
            args = rest.split(")", 1)[0]
            operands = re.findall(r"%([\w.\-]+)", args)
            nbytes = shapes[iname] + sum(shapes.get(o, 0.0) for o in operands)
            if op == "while":
                body = re.search(r"body=%([\w.\-]+)", rest).group(1)
                trips = re.search(r'"known_trip_count":\{"n":"(\d+)"', rest)
                out += walk(body, times * (int(trips.group(1)) if trips else 1))
                continue
            if op == "fusion":
                kind = "fusion " + (re.search(r"kind=(\w+)", rest) or re.search("()", "")).group(1)
                custom = re.search(r'"fusion_backend_config":\{"kind":"([^"]+)"', rest)
                kind += f" {custom.group(1)}" if custom else ""
            elif op == "custom-call":
                kind = "custom-call " + re.search(r'custom_call_target="([^"]+)"', rest).group(1)
            else:
                kind = op
            out += [(kind, nbytes, iname)] * times
        return out
    return walk(entry, 1)


_MATMUL_KINDS = ("cudnn$conv", "cudnn$fusion", "gemm", "cublas", "xla.gpu.triton")


def is_matmul_kernel(kind: str) -> bool:
    """Whether an optimised module's kernel kind (hlo_kernels) is a matmul-class one: a cuDNN
    convolution or fusion, a cuBLAS / Triton GEMM, a Pallas (Triton) kernel."""
    return any(k in kind for k in _MATMUL_KINDS)


def print_kernels(kernels, bw: float, top: int, head: str) -> None:
    by = collections.defaultdict(lambda: [0, 0.0])
    for kind, b, _ in kernels:
        by[kind][0] += 1
        by[kind][1] += b
    total = sum(b for _, b, _ in kernels)
    print(f"{head}{len(kernels)} kernels per step, {total / 1e9:.1f} GB of operands and results: "
          f"{total / bw * 1e3:.2f} ms at {bw / 1e12:g} TB/s")
    for kind, (n, b) in sorted(by.items(), key=lambda kv: -kv[1][1])[:top]:
        print(f"  {b / 1e9:8.2f} GB  {b / bw * 1e3:7.2f} ms  x{n:<5d} {kind}")


def print_hlo(path: str, bw: float, top: int) -> None:
    import gzip
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        print_kernels(hlo_kernels(f.read()), bw, top, f"{path}: ")


def lowered_step(config, stage: str, batch: int):
    """The stage's train step traced as on a GPU on abstract shapes, lowered for CUDA: StableHLO text.
    Without gradient accumulation (train.accumulate), whose loop body the text holds once: the
    same model FLOPs, all counted."""
    config = config_lib.apply_overrides(copy.deepcopy(config), ["train.accumulate=1"])
    _, _, _, state, example, step_fn = build_step(config, stage, batch, abstract=True)
    return cpu_kernels.lower_for_gpu(lambda: step_fn.trace(state, example)).as_text()


def compile_only_target(path: str):
    """(a training.sharding.Sharding over one compile-only CUDA device, its device kind) for the
    GpuTargetConfigProto text at `path`: jit for it runs XLA's GPU compiler on this host, no GPU
    (jax's CUDA plugin installed, its backend not started)."""
    from jax.experimental import topologies
    from sgf_jax.training import sharding as sharding_lib
    jax.config.update("jax_platforms", "cpu")  # no CUDA backend to start (no GPU or driver here)
    with open(path) as f:
        target = f.read()
    try:
        topo = topologies.get_topology_desc(platform="cuda", target_config=target, topology="1x1x1")
    except Exception as e:  # noqa: BLE001 - the plugin missing or the config unreadable: say which
        raise SystemExit(f"--compile: no compile-only CUDA device for --target-config {path} ({e}); it "
                         f"needs jax's CUDA plugin, no GPU: pip install 'jax[cuda13]=={jax.__version__}'")
    kind = re.search(r'device_description_str:\s*"([^"]+)"', target)
    mesh = jax.sharding.Mesh(np.array(topo.devices), ("data",), axis_types=(jax.sharding.AxisType.Auto,))
    return sharding_lib.Sharding(mesh), (kind.group(1) if kind else "NVIDIA H100 80GB HBM3")


def compiled_step(config, stage: str, batch: int, sharding, device_kind: str):
    """The stage's train step (as the config runs it) compiled by XLA's GPU compiler for the
    compile-only device of `sharding`: the jax.stages.Compiled."""
    _, _, _, state, example, step_fn = build_step(config, stage, batch, abstract=True, sharding=sharding)
    with cpu_kernels.tracing_for("gpu"), cpu_kernels.abstract_gpu(device_kind, axis="data"):
        lowered = step_fn.trace(state, example).lower(lowering_platforms=("cuda",))
    return lowered.compile()


def compile_tilings(specs: str, target, batch: int = 32, heads: int = 4, head_size: int = 32,
                    nodes=(3342, 2562)) -> None:
    """Compile the Pallas attention's forward + backward (bfloat16, with dropout) at the paper's
    stage-2 shapes for each tiling of `specs` ('block_q,block_k[,warps[,stages]];...') on the
    compile-only device: Triton compiles each kernel for it, so a tiling over the GPU's shared
    memory fails here, as it would there."""
    import jax.numpy as jnp
    from sgf_jax.models import attention_pallas
    sharding, kind = target
    rep = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
    for spec in specs.split(";"):
        tiles = attention_pallas.Tiles.parse(spec)
        for n in nodes:
            q = jax.ShapeDtypeStruct((batch, heads, n, head_size), jnp.bfloat16, sharding=rep)
            words = jax.ShapeDtypeStruct((4,), jnp.uint32, sharding=rep)

            def loss(q, k, v, words, tiles=tiles):
                o = attention_pallas.attention(q, k, v, scale=head_size ** -0.5, words=words,
                                               threshold=6554, keep_scale=1 / 0.9, tiles=tiles)
                return jnp.sum(o.astype(jnp.float32))
            t = time.perf_counter()
            try:
                with cpu_kernels.tracing_for("gpu"), cpu_kernels.abstract_gpu(kind, axis="data"):
                    lowered = jax.jit(jax.grad(loss, argnums=(0, 1, 2))).trace(q, q, q, words).lower(
                        lowering_platforms=("cuda",))
                kernels = lowered.compile().as_text().count("xla.gpu.triton")
                print(f"  tiles {spec:12s} N {n}: compiled for {kind} in {time.perf_counter() - t:.0f} s "
                      f"({kernels} Triton kernels)")
            except Exception as e:  # noqa: BLE001 - report each tiling, go on
                print(f"  tiles {spec:12s} N {n}: does not compile: {type(e).__name__}: {str(e)[:300]}")


def report_compiled(config, stage: str, name: str, batch: int, target, args, matmul_s: float,
                    model_flops: float, peak: float, bw: float) -> None:
    from train_step import compiled_memory
    t = time.perf_counter()
    compiled = compiled_step(config, stage, batch, *target)
    secs = time.perf_counter() - t
    text = compiled.as_text()
    kernels = hlo_kernels(text)
    memory = compiled_memory(compiled)
    mem = f"{memory / 2**30:.2f} GiB" if memory is not None else "n/a"
    print_kernels(kernels, bw, args.top + 4,
                  f"  compiled for {target[1]} (compile-only: XLA's own fusions and layouts, default "
                  f"cuDNN / GEMM algorithms) in {secs:.0f} s; memory analysis {mem}; ")
    other = sum(b for kind, b, _ in kernels if not is_matmul_kernel(kind))
    total_s = matmul_s + other / bw
    print(f"  the other kernels (elementwise, reductions, copies): {other / 1e9:.1f} GB, {other / bw * 1e3:.2f} ms "
          f"at {bw / 1e12:g} TB/s; with the matmul-class roofline {total_s * 1e3:.2f} ms -> MFU ceiling "
          f"{100 * model_flops / peak / total_s:5.1f}%")
    if args.dump:
        import gzip
        import os
        os.makedirs(args.dump, exist_ok=True)
        path = os.path.join(args.dump, name.replace(" ", "_") + ".after_optimizations.txt.gz")
        with gzip.open(path, "wt") as f:
            f.write(text)
        print(f"  kept {path}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/synth.py:paper")
    p.add_argument("--batch", type=int, default=0, help="global batch (0: the config's, 32)")
    p.add_argument("--dtype", default="bfloat16")
    p.add_argument("--stages", default="pose,shape")
    p.add_argument("--attention", default="xla,pallas", help="attention_impl values for the shape stage")
    p.add_argument("--peak-tflops", type=float, default=989.0, help="dense peak at --dtype (H100 SXM bf16: 989)")
    p.add_argument("--bandwidth", type=float, default=3.35, help="device memory TB/s (H100 SXM: 3.35)")
    p.add_argument("--top", type=int, default=5, help="the costliest op shapes listed per step")
    p.add_argument("--hlo", default="", help="an optimised HLO module's text (.txt or .txt.gz) to read "
                                             "instead of lowering (module docstring)")
    p.add_argument("--compile", action="store_true",
                   help="also compile each step with XLA's GPU compiler for --target-config, no GPU "
                        "needed (jax's CUDA plugin installed; module docstring)")
    p.add_argument("--target-config", default=str(pathlib.Path(__file__).parent / "gpu_targets" / "h100_sxm.txtpb"),
                   help="XLA GpuTargetConfigProto text for --compile")
    p.add_argument("--dump", default="", help="with --compile: keep each optimised module here (gzipped)")
    p.add_argument("--tiles", default="", help="with --compile: only compile the Pallas attention at the "
                                               "paper's shapes for these tilings ('128,64;64,128,8')")
    p.add_argument("overrides", nargs="*", help="dotted config overrides")
    args = p.parse_args(argv)
    peak, bw = args.peak_tflops * 1e12, args.bandwidth * 1e12
    if args.hlo:
        print_hlo(args.hlo, bw, max(args.top, 12))
        return
    target = compile_only_target(args.target_config) if args.compile else None
    if args.tiles:
        if target is None:
            raise SystemExit("--tiles needs --compile")
        compile_tilings(args.tiles, target)
        return
    print(f"jax {jax.__version__}, config {args.config}, {args.dtype}; roofline at {args.peak_tflops:g} TFLOP/s, "
          f"{args.bandwidth:g} TB/s (ridge {peak / bw:.0f} FLOP/byte)")
    for stage in args.stages.split(","):
        for attn in (args.attention.split(",") if stage == "shape" else [""]):
            ov = [f"model.dtype={args.dtype}", "model.graformer.attention_block=0"] + list(args.overrides)
            ov += [f"model.graformer.attention_impl={attn}"] if attn else []
            ov += [f"data.batch_size={args.batch}"] if args.batch else []
            config = config_lib.apply_overrides(config_lib.load_config(args.config), ov)
            batch = config.data.batch_size
            t = time.perf_counter()
            text = lowered_step(config, stage, batch)
            ops = matmul_ops(text, _real_nodes(text))
            lowered_s = time.perf_counter() - t
            by = collections.defaultdict(lambda: np.zeros(4))
            for kind, f_exec, f_model, b, _ in ops:
                by[kind] += (f_exec, f_model, b, max(f_exec / peak, b / bw))
            total = sum(by.values())
            name = f"{stage}" + (f" attention {attn}" if attn else "")
            print(f"\n{name}: batch {batch}, lowered in {lowered_s:.0f} s; model {total[1] / 1e12:.2f} TFLOP "
                  f"per step in {len(ops)} matmul-class ops")
            for kind, (f_exec, f_model, b, secs) in sorted(by.items(), key=lambda kv: -kv[1][3]):
                print(f"  {kind:9s} {f_exec / 1e12:7.2f} TFLOP  {b / 1e9:7.1f} GB  {f_exec / b:6.0f} FLOP/byte  "
                      f"roofline {secs * 1e3:7.2f} ms")
            print(f"  {'all':9s} {total[0] / 1e12:7.2f} TFLOP  {total[2] / 1e9:7.1f} GB  roofline "
                  f"{total[3] * 1e3:7.2f} ms  ->  MFU ceiling {100 * total[1] / peak / total[3]:5.1f}% "
                  f"(compute alone: {total[0] / peak * 1e3:.2f} ms)")
            gathers = re.findall(r"stablehlo\.\w*gather.*-> tensor<([^>]*)>", text)
            print(f"  not counted: {len(gathers)} gathers (the graph convolutions' neighbour rows), "
                  f"{_nbytes(gathers) / 1e9:.1f} GB of outputs if each were written out (XLA fuses a "
                  f"gather into its consumer where it can)")
            costly = collections.defaultdict(lambda: np.zeros(2))
            for kind, f_exec, _, b, sig in ops:
                costly[kind, sig] += (max(f_exec / peak, b / bw), 1)
            for (kind, sig), (secs, cnt) in sorted(costly.items(), key=lambda kv: -kv[1][0])[:args.top]:
                print(f"    {secs * 1e3:6.2f} ms  x{int(cnt):<3d} {kind:9s} {sig}")
            if target is not None:  # the step as the config runs it (XLA's attention blocked, if so)
                as_run = [o for o in ov if not o.startswith("model.graformer.attention_block=")]
                run = config_lib.apply_overrides(config_lib.load_config(args.config), as_run)
                report_compiled(run, stage, f"{stage}_{attn or 'pose'}_{args.dtype}_b{batch}", batch, target,
                                args, total[3], total[1], peak, bw)


def _real_nodes(text: str) -> dict[int, int]:
    """Padded node count -> real one for the Pallas kernels' operands (BH, Np, c): the smallest
    (BH, n, c) array in the module with Np - tile < n <= Np (the unpadded q, k, v)."""
    from sgf_jax.models.attention_pallas import DEFAULT_TILES
    tile = max(DEFAULT_TILES.block_q, DEFAULT_TILES.block_k)
    out = {}
    for bh, npad, c in set(re.findall(r"xla\.gpu\.triton.*?: \(tensor<(\d+)x(\d+)x(\d+)x", text)):
        npad = int(npad)
        sizes = [int(n) for n in re.findall(rf"tensor<{bh}x(\d+)x{c}x", text) if npad - tile < int(n) <= npad]
        out[npad] = min(sizes) if sizes else npad
    return out


if __name__ == "__main__":
    main()
