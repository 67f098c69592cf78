"""Where a train step's time goes: XLA's per-op times of the real step, from a jax.profiler trace.

    python benchmarks/profile_step.py                          # tiny config, shape stage, 10 steps
    python benchmarks/profile_step.py --stage pose --top 15
    python benchmarks/profile_step.py --config configs/synth.py:paper --batch 1 --steps 2
    python benchmarks/profile_step.py model.graformer.attention_impl=xla   # any dotted override

Builds the task, state and jitted step with benchmarks/train_step.py's build_step (the training
loop's step), runs a few warm-up steps, then traces --steps steps with jax.profiler and reads the trace
back (jax.profiler.ProfileData). Prints the wall time per step (the profiler adds some), each
XLA thread's busy time, the time per kind of op (HLO op names without their numeric suffix:
'ffi_call' are the project's C++ kernels, 'dot_general' XLA's matmuls, '*_fusion' its fused
elementwise loops), and the --top single ops with the model code that emitted them (the HLO
metadata's op_name, e.g. sgf/refine_graformer/attention0/...), all per step. On CPU an op's
time is that of the thread that ran it (a C++ kernel's parallel share on other threads is not
in it); the GPU's streams appear as their own lines where there is one.
"""
from __future__ import annotations

import argparse
import collections
import glob
import re
import tempfile
import time

import jax

from sgf_jax import config as config_lib
from train_step import build_step

_META = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{op_name=\"([^\"]*)\"")
_TARGET = re.compile(r"custom_call_target=\"([^\"]*)\"")


def op_sources(hlo_text: str) -> dict:
    """HLO instruction name -> the op_name of its metadata (the jax code that emitted it), after the
    FFI target's name for the C++ kernels' calls."""
    out = {}
    for line in hlo_text.splitlines():
        m = _META.match(line)
        if m:
            t = _TARGET.search(line)
            out[m.group(1)] = (f"[{t.group(1)}] " if t else "") + re.sub(r"^jit\(\w+\)/", "", m.group(2))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/synth.py:tiny")
    p.add_argument("--stage", default="shape", choices=("pose", "shape"))
    p.add_argument("--batch", type=int, default=0, help="global batch (0: the config's data.batch_size)")
    p.add_argument("--steps", type=int, default=10, help="traced steps")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--top", type=int, default=25)
    p.add_argument("overrides", nargs="*", help="dotted config overrides, e.g. model.conv_impl=xla")
    args = p.parse_args(argv)
    config = config_lib.apply_overrides(config_lib.load_config(args.config), list(args.overrides))
    batch = args.batch or config.data.batch_size
    _, _, _, state, example, step_fn = build_step(config, args.stage, batch)
    compiled = step_fn.lower(state, example).compile()
    sources = op_sources(compiled.as_text())
    for _ in range(args.warmup):
        state, metrics = compiled(state, example)
        jax.block_until_ready(metrics)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        with jax.profiler.trace(d):
            for _ in range(args.steps):
                state, metrics = compiled(state, example)
                jax.block_until_ready(metrics)
        wall = (time.perf_counter() - t) / args.steps
        files = glob.glob(f"{d}/**/*.xplane.pb", recursive=True)
        if not files:
            raise SystemExit(f"profile_step: the profiler wrote no trace under {d}")
        profile = jax.profiler.ProfileData.from_file(files[0])
        threads, ops = collections.Counter(), collections.Counter()
        for plane in profile.planes:
            for line in plane.lines:
                if line.name == "python":
                    continue
                for ev in line.events:
                    if ev.name.startswith("ThunkExecutor"):  # the executor's own spans, not ops
                        continue
                    threads[f"{plane.name} {line.name}"] += ev.duration_ns
                    ops[ev.name] += ev.duration_ns
    n = args.steps
    ms = lambda ns: ns / 1e6 / n
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind}, {args.config} {' '.join(args.overrides)}: "
          f"stage {args.stage}, batch {batch}; {n} traced steps, {wall * 1e3:.1f} ms wall per step "
          f"(under the profiler); per step:")
    for name, ns in threads.most_common():
        if ms(ns) >= 0.1:
            print(f"  busy {ms(ns):8.1f} ms  {name}")
    kinds = collections.Counter()
    for name, ns in ops.items():
        kinds[re.sub(r"\.\d+$", "", name)] += ns
    print("by kind of op:")
    for name, ns in kinds.most_common(15):
        print(f"  {ms(ns):8.1f} ms  {name}")
    print(f"top {args.top} ops:")
    for name, ns in ops.most_common(args.top):
        print(f"  {ms(ns):8.1f} ms  {name:24s} {sources.get(name, '')[:120]}")


if __name__ == "__main__":
    main()
