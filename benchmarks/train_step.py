"""The full train step (sgf_jax.training.step), examples/s and memory, per stage and conv lowering.

    python benchmarks/train_step.py                                   # tiny config, both stages
    python benchmarks/train_step.py --config configs/synth.py:paper --batch 1 --impls stacked2d,direct
    python benchmarks/train_step.py --config configs/synth.py:paper --batch 1 --impls xla,stacked2d --xla-steps 1
    python benchmarks/train_step.py --config configs/synth.py:paper --batch 32 --stages shape --impls xla --compile-only
    python benchmarks/train_step.py --config configs/synth.py:paper --batch 32 --impls direct --accumulate 1,4,32 --compile-only

Builds the real task (HandObjectTask on the config's source), one example batch repeated to
--batch, the TrainState of each stage, and the jitted, donated step the training loop runs
(compile_train_step). Compiled ahead of time (compile seconds printed, not timed as a step).
Reports the median step seconds, examples/s, the ratio against the first impl of --impls measured
in this run, XLA's memory analysis of the compiled step (arguments + outputs + temporaries,
i.e. its peak working set; aliased/donated buffers counted once), the device's own peak where the
backend reports it (GPU), the process's peak RSS so far, and XLA's FLOP count of the step as lowered
(for a blocked attention, of the step lowered without blocking: model FLOPs, no recompute).
--accumulate K1,K2,...: the step with train.accumulate = each (micro-batches of batch / K), the
ratios of the memory and the step time against the first.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import resource
import statistics
import time

import jax
import numpy as np

from sgf_jax import config as config_lib
from sgf_jax.models import conv3d
from sgf_jax.training import optim, sharding as sharding_lib, step as step_lib
from sgf_jax.training.state import create_state
from sgf_jax.training.task import build_task


def _gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:.2f} GiB"


def compiled_memory(compiled) -> float | None:
    """Peak bytes of a compiled executable from XLA's memory analysis (None if unavailable)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    if m is None:
        return None
    return (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
            - m.alias_size_in_bytes)


def device_peak() -> float | None:
    stats = jax.local_devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def rss_peak() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0  # Linux: KiB


def _flops(staged) -> float | None:
    try:
        cost = staged.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        return float(cost.get("flops", 0.0)) or None
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None


def build_step(config, stage: str, batch: int, abstract: bool = False, sharding=None):
    """The training loop's jitted step of ``stage`` for ``config`` and what it runs on:
    (task, tx, sharding, state, example, step_fn), one example batch repeated to ``batch``.
    abstract: state and example as jax.ShapeDtypeStructs (nothing initialised or allocated; for
    lowering only, e.g. benchmarks/gpu_roofline.py). sharding: the training.sharding.Sharding to
    jit for (default: over this process's devices; gpu_roofline passes one over compile-only GPUs)."""
    jax.config.update("jax_default_prng_impl", config.prng_impl)  # as the training loop does
    task = build_task(config)
    sharding = sharding or sharding_lib.Sharding.create()
    rng = jax.random.PRNGKey(0)
    tx = optim.make_optimizer(config_lib.view(optim.OptimConfig, config.optim), 1000)
    make_state = lambda v, r: create_state(v, tx, task.trained_modules(stage), r)  # noqa: E731
    if abstract:
        one = task.example_batch(1)  # parameters don't depend on the batch size
        example = {k: jax.ShapeDtypeStruct((batch,) + v.shape[1:], v.dtype) for k, v in one.items()}
        state = jax.eval_shape(make_state, jax.eval_shape(task.init, rng, one), rng)
    else:  # initialised on one example: the parameters don't depend on the batch size, and the
        # init's forward at a batch that only fits with train.accumulate might not fit
        example = sharding.global_batch(task.example_batch(batch))
        state = jax.jit(make_state)(jax.jit(task.init)(rng, task.example_batch(1)), rng)
    step_fn = step_lib.compile_train_step(task, tx, stage, sharding, state, example,
                                          config.train.accumulate)
    return task, tx, sharding, state, example, step_fn


def measure(config, stage: str, batch: int, steps: int, compile_only: bool = False) -> dict:
    """Build, compile and time ``steps`` train steps of ``stage``; returns the figures.

    compile_only: stop after compiling (memory analysis and FLOPs, no step is run: for a batch
    whose step would not fit this machine)."""
    task, tx, sharding, state, example, step_fn = build_step(config, stage, batch)
    t = time.perf_counter()
    lowered = step_fn.lower(state, example)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t
    # Model FLOPs: XLA's count of the step as lowered (before optimisation). The blocked attention
    # (model.graformer.attention_block) recomputes each block in the backward and runs in a loop,
    # whose body XLA's count sees once: so count the same step lowered without blocking. XLA counts
    # nothing inside the C++ CPU kernels (convolutions, ChebConv, attention) or the Pallas attention
    # kernels (attention_impl 'pallas'): there count a fresh trace in pure XLA (conv3d.portable(),
    # the same function). An accumulated step (train.accumulate) runs its micro-batches in a loop
    # too: count the step without accumulation (the same model FLOPs).
    flops = _flops(lowered)
    blocked = stage == "shape" and int(config.model.graformer.get("attention_block", 0)) > 0
    pallas = stage == "shape" and config.model.graformer.get("attention_impl") == "pallas"
    cpu_kernels = jax.default_backend() == "cpu"
    accumulated = config.train.accumulate > 1
    if blocked or cpu_kernels or pallas or accumulated:
        flat = config_lib.apply_overrides(copy.deepcopy(config), ["model.graformer.attention_block=0"])
        with conv3d.portable():
            flops = _flops(step_lib.compile_train_step(task.with_model_config(flat) if blocked else task, tx,
                                                       stage, sharding, state, example).lower(state, example))
    if compile_only:
        return {"compile_s": compile_s, "step_s": None, "steps": 0, "xla_bytes": compiled_memory(compiled),
                "device_peak": None, "rss": rss_peak(), "flops": flops, "loss": None}
    state, metrics = compiled(state, example)  # warm-up (first-run allocations)
    jax.block_until_ready(metrics)
    times = []
    for _ in range(steps):
        t = time.perf_counter()
        state, metrics = compiled(state, example)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t)
    loss = float(jax.device_get(metrics["loss"]))
    if not np.isfinite(loss):
        raise RuntimeError(f"stage {stage}: non-finite loss {loss} in the benchmark steps")
    return {"compile_s": compile_s, "step_s": statistics.median(times), "steps": len(times),
            "xla_bytes": compiled_memory(compiled), "device_peak": device_peak(),
            "rss": rss_peak(), "flops": flops, "loss": loss}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/synth.py:tiny")
    p.add_argument("--batch", type=int, default=0, help="global batch (0: the config's data.batch_size)")
    p.add_argument("--stages", default="pose,shape")
    p.add_argument("--impls", default="xla,stacked2d,direct", help="model.conv_impl values; the first is the baseline")
    p.add_argument("--dtype", default="", help="model.dtype override (float32 | bfloat16)")
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--xla-steps", type=int, default=1, help="timed steps of the native-XLA baseline")
    p.add_argument("--json", default="", help="append one JSON line per measurement to this file")
    p.add_argument("--compile-only", action="store_true",
                   help="compile and report XLA's memory analysis and FLOPs; run no step")
    p.add_argument("--accumulate", default="1", help="train.accumulate values (micro-batches per step); "
                   "the first is the baseline of the memory ratio")
    p.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. model.posenet.width=1.0")
    args = p.parse_args(argv)
    print(f"jax {jax.__version__} on {jax.device_count()} x {jax.devices()[0].device_kind}, "
          f"config {args.config}, load average {os.getloadavg()[0]:.2f} at start")
    accumulates = [int(k) for k in args.accumulate.split(",")]
    for stage in args.stages.split(","):
        base, base_mem = None, None
        for impl in args.impls.split(","):
            for accumulate in accumulates:
                ov = [f"model.conv_impl={impl}", f"train.accumulate={accumulate}"] + list(args.overrides)
                if args.dtype:
                    ov.append(f"model.dtype={args.dtype}")
                config = config_lib.apply_overrides(config_lib.load_config(args.config), ov)
                batch = args.batch or config.data.batch_size
                if args.batch:
                    config = config_lib.apply_overrides(config, [f"data.batch_size={batch}"])
                r = measure(config, stage, batch, args.xla_steps if impl == "xla" else args.steps,
                            args.compile_only)
                base_mem = base_mem or r["xla_bytes"]
                gflop = f" {r['flops'] / 1e9:.0f} GFLOP/step" if r["flops"] else ""
                acc = f" acc {accumulate:<2d}" if len(accumulates) > 1 else ""
                first = f"{args.impls.split(',')[0]}" + (f" acc {accumulates[0]}" if acc else "")
                mem_ratio = (f" ({r['xla_bytes'] / base_mem:.2f}x of {first})"
                             if len(accumulates) > 1 and r["xla_bytes"] and base_mem else "")
                if args.compile_only:
                    print(f"{stage:5s} {impl:10s} b{batch:<3d}{acc} {config.model.dtype:8s} compile "
                          f"{r['compile_s']:6.1f} s  xla-peak {_gib(r['xla_bytes'] or 0)}{mem_ratio} "
                          f"(temporaries + arguments + outputs){gflop}", flush=True)
                else:
                    base = base or r["step_s"]
                    mem = " ".join(f"{k} {_gib(r[key])}" + (mem_ratio if key == "xla_bytes" else "")
                                   for k, key in (("xla-peak", "xla_bytes"), ("device-peak", "device_peak"),
                                                  ("rss", "rss")) if r[key] is not None)
                    print(f"{stage:5s} {impl:10s} b{batch:<3d}{acc} compile {r['compile_s']:6.1f} s  step median "
                          f"{r['step_s']:7.3f} s ({r['steps']} steps)  {batch / r['step_s']:7.2f} ex/s  "
                          f"{base / r['step_s']:5.2f}x vs {first}  {mem}{gflop}  "
                          f"loss {r['loss']:.4g}  [load {os.getloadavg()[0]:.1f}]", flush=True)
                if args.json:
                    with open(args.json, "a") as f:
                        f.write(json.dumps({"config": args.config, "stage": stage, "impl": impl,
                                            "dtype": config.model.dtype, "batch": batch,
                                            "accumulate": accumulate,
                                            "attention": config.model.graformer.attention_impl,
                                            "device_kind": jax.devices()[0].device_kind,
                                            "num_devices": jax.device_count(), **r}) + "\n")

if __name__ == "__main__":
    main()
