"""Compile time of a jitted parameter init under JAX's PRNG implementations (threefry vs rbg).

Why runs use `prng_impl='rbg'` (configs/common.py): on XLA:CPU the threefry random-bit kernels of
every initialiser make `jax.jit(model.init)` compile slowly. Each implementation is measured in a
fresh subprocess (the PRNG implementation is a process-wide setting), `--reps` times; medians and
the ratio are printed.

    python benchmarks/init_compile.py [--grid 32] [--width 0.5] [--reps 3]
"""

import argparse
import json
import os
import statistics
import subprocess
import sys

CHILD = r"""
import json, sys, time
import jax, jax.numpy as jnp
from sgf_jax.models.posenet import PoseNet, PoseNetConfig
grid, width = int(sys.argv[1]), float(sys.argv[2])
model = PoseNet(PoseNetConfig(grid=grid, width=width))
x = jnp.zeros((1, grid, grid, grid, 1))
lowered = jax.jit(lambda x: model.init(jax.random.PRNGKey(0), x)).lower(x)
t0 = time.perf_counter()
lowered.compile()
print(json.dumps({"compile_s": time.perf_counter() - t0}))
"""


def measure(impl: str, grid: int, width: float) -> float:
    env = dict(os.environ, JAX_DEFAULT_PRNG_IMPL=impl, JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"),
               JAX_ENABLE_COMPILATION_CACHE="false")
    out = subprocess.run([sys.executable, "-c", CHILD, str(grid), str(width)], env=env,
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])["compile_s"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--width", type=float, default=0.5)
    p.add_argument("--reps", type=int, default=3)
    a = p.parse_args()
    med = {}
    for impl in ("threefry2x32", "rbg"):
        times = [measure(impl, a.grid, a.width) for _ in range(a.reps)]
        med[impl] = statistics.median(times)
        print(f"PoseNet {a.grid}^3 width {a.width}: jit(init) compile, {impl:13s} median "
              f"{med[impl]:6.2f} s  ({', '.join(f'{t:.2f}' for t in times)})")
    print(f"ratio threefry2x32 / rbg: {med['threefry2x32'] / med['rbg']:.1f}x")


if __name__ == "__main__":
    main()
