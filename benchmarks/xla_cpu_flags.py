"""XLA:CPU's library choice for convolutions and dots: YNNPACK (jaxlib's default) vs Eigen (sgf_jax's).

    python benchmarks/xla_cpu_flags.py [--nets posenet,voxelnet] [--configs paper] [--reps 2]

Runs benchmarks/networks.py (the project's 'stacked2d' lowering, one training-mode fwd+bwd step)
twice, in fresh processes: once with SGF_JAX_XLA_CPU_FLAGS=0 (jaxlib's default: YNNPACK takes
convolutions and dots) and once as sgf_jax configures XLA (sgf_jax/runtime.py: YNNPACK off, XLA's
Eigen kernels), alternating the two per network so a changing machine load hits both alike.
Prints both medians and the ratio. The XLA flags are process-wide, so two processes are needed.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import re
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent
LINE = re.compile(r"^(\w+)\s+(\w+)\s+(\S+)\s+(b\d+)\s+(\w+)\s+setup.*fwd\+bwd median\s+([\d.]+) s")


def run(net, config, reps, flags_on):
    env = dict(os.environ, SGF_JAX_XLA_CPU_FLAGS="auto" if flags_on else "0")
    if not flags_on:
        env.pop("XLA_FLAGS", None)
    cmd = [sys.executable, str(HERE / "networks.py"), "--nets", net, "--configs", config,
           "--impls", "stacked2d", "--reps", str(reps)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        m = LINE.match(line.strip())
        if m:
            return float(m.group(6)), " ".join(m.group(1, 2, 3, 4))
    raise RuntimeError(f"no timing line in the output of {' '.join(cmd)}:\n{out}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nets", default="posenet,voxelnet")
    ap.add_argument("--configs", default="paper")
    ap.add_argument("--reps", type=int, default=2)
    args = ap.parse_args()
    from sgf_jax import runtime
    print(f"sgf_jax flags: {' '.join(runtime.CPU_FLAGS)}; {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.2f} at start")
    for config in args.configs.split(","):
        for net in args.nets.split(","):
            base, what = run(net, config, args.reps, flags_on=False)
            ours, _ = run(net, config, args.reps, flags_on=True)
            print(f"{what:28s} fwd+bwd  YNNPACK (jaxlib default) {base:7.3f} s   Eigen (sgf_jax) {ours:7.3f} s"
                  f"   {base / ours:4.2f}x", flush=True)
    print(f"load average {os.getloadavg()[0]:.2f} at end")


if __name__ == "__main__":
    main()
