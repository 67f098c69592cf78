"""glibc malloc settings on vs off, in alternating processes: sgf_jax.runtime.configure_malloc
(opt-in, --setting malloc) or glibc's transparent-huge-page tunable (--setting thp; what
`python -m sgf_jax.train` runs with, sgf_jax.runtime.thp_environment).

    python benchmarks/malloc.py                                  # PoseNet 88^3 b1, 'direct' and PyTorch
    python benchmarks/malloc.py --setting thp --pairs 4
    python benchmarks/malloc.py --net voxelnet --grid 44 --pairs 4 --impls direct
    python benchmarks/malloc.py --script "benchmarks/chebconv.py --reps 10" --grep "layer|basis" --pairs 2

The settings are process-wide and made at the start, so each measurement is a fresh process:
'malloc': SGF_JAX_MALLOC unset ('off', glibc's defaults) or =1 ('on', mallopt when sgf_jax is
imported); 'thp': GLIBC_TUNABLES without or with glibc.malloc.hugetlb=1 (glibc >= 2.35 then asks
the kernel for transparent huge pages, madvise(MADV_HUGEPAGE), on the memory it maps). Processes run in
pairs, the order alternating (off/on, on/off, ...) so the machine's drifts in speed hit both alike.
Each process times --reps training-mode fwd+bwd steps of benchmarks/networks.py (after one warm-up
step) and reports its setup (compile) seconds, its median seconds per step, the minor page faults per step (getrusage; the
kernel zero-filling freshly mapped memory) and its peak resident size. Printed: every process, the
medians over processes and the ratio off/on measured in this run. The PyTorch entry ('torch') runs in
the same processes: the setting is made for the whole process, PyTorch's allocations included.
With --script, each process runs that benchmark script instead (its own arguments), and the lines of
its output that match --grep are printed per process.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shlex
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def child(args) -> None:
    import sgf_jax  # noqa: F401  (makes the malloc settings when SGF_JAX_MALLOC=1)
    from sgf_jax import runtime

    sys.path.insert(0, HERE)
    import networks

    out = {"settings": runtime.configure_malloc() + [t for t in os.environ.get("GLIBC_TUNABLES", "").split(":")
                                                     if t]}
    for impl in args.impls.split(","):
        if impl == "torch":
            import torch
            torch.set_num_threads(os.cpu_count() or 1)
            setup, step = networks.torch_step(args.net, args.grid, args.batch)
        else:
            setup, step = networks.jax_step(args.net, args.grid, args.batch, impl)
        step()
        times, faults = [], []
        for _ in range(args.reps):
            f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t = time.perf_counter()
            step()
            times.append(time.perf_counter() - t)
            faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
        out[impl] = {"s": statistics.median(times), "faults": statistics.median(faults), "setup": setup}
    out["maxrss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print("RESULT " + json.dumps(out), flush=True)


SETTING = "malloc"  # or "thp" (--setting)


def _env(mode: str) -> dict:
    from sgf_jax import runtime

    env = dict(os.environ)
    env.pop("SGF_JAX_MALLOC", None)
    env.pop(runtime.THP_ENV, None)
    env["GLIBC_TUNABLES"] = runtime.without_thp_tunable(env.get("GLIBC_TUNABLES", ""))
    if mode == "on" and SETTING == "malloc":
        env["SGF_JAX_MALLOC"] = "1"
    if mode == "on" and SETTING == "thp":
        env.update(runtime.thp_environment(env))
    return env


def scripts(args) -> None:
    cmd = [sys.executable] + shlex.split(args.script)
    print(f"{args.script}: {args.pairs} pairs of processes; load {os.getloadavg()[0]:.2f}", flush=True)
    for i in range(args.pairs):
        for mode in (("off", "on") if i % 2 == 0 else ("on", "off")):
            r = subprocess.run(cmd, env=_env(mode), capture_output=True, text=True)
            if r.returncode != 0:
                sys.exit(f"{args.script} ({mode}) failed, rc {r.returncode}:\n{r.stdout}\n{r.stderr}")
            print(f"  pair {i + 1} {SETTING} {mode}:")
            for line in r.stdout.splitlines():
                if re.search(args.grep, line):
                    print(f"    {line.strip()}")
            sys.stdout.flush()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--net", default="posenet", choices=("posenet", "voxelnet"))
    p.add_argument("--grid", type=int, default=88)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--impls", default="direct,torch", help="conv impls of networks.py and/or 'torch'")
    p.add_argument("--reps", type=int, default=5, help="timed steps per process")
    p.add_argument("--pairs", type=int, default=4, help="off/on process pairs")
    p.add_argument("--script", help="run this benchmark command line (script and its arguments) instead")
    p.add_argument("--grep", default=".", help="with --script: print the output lines matching this regex")
    p.add_argument("--setting", default="malloc", choices=("malloc", "thp"))
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    global SETTING
    SETTING = args.setting
    if args.child:
        return child(args)
    if args.script:
        return scripts(args)
    impls = args.impls.split(",")
    if "torch" in impls:
        try:
            import torch  # noqa: F401
        except ImportError:
            print("torch not importable: skipping the PyTorch entry (pip install -e '.[bench]')")
            impls.remove("torch")
    print(f"setting {SETTING}; {args.net} grid {args.grid} batch {args.batch}, impls {','.join(impls)}; "
          f"{args.pairs} pairs of processes x {args.reps} steps; load {os.getloadavg()[0]:.2f}", flush=True)
    results = {"off": [], "on": []}
    for i in range(args.pairs):
        for mode in (("off", "on") if i % 2 == 0 else ("on", "off")):
            env = _env(mode)
            cmd = [sys.executable, os.path.abspath(__file__), "--child", "--net", args.net,
                   "--grid", str(args.grid), "--batch", str(args.batch), "--impls", ",".join(impls),
                   "--reps", str(args.reps)]
            r = subprocess.run(cmd, env=env, capture_output=True, text=True)
            line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
            if r.returncode != 0 or not line:
                sys.exit(f"child process ({mode}) failed, rc {r.returncode}:\n{r.stdout}\n{r.stderr}")
            res = json.loads(line[-1][len("RESULT "):])
            results[mode].append(res)
            cells = "  ".join(f"{impl} {res[impl]['s']:.3f} s ({res[impl]['faults']:.0f} faults/step, "
                              f"setup {res[impl]['setup']:.1f} s)"
                              for impl in impls)
            print(f"  pair {i + 1} {SETTING} {mode:3s}: {cells}  peak RSS {res['maxrss_gib']:.2f} GiB"
                  f"  settings {res['settings'] or '-'}", flush=True)
    print("medians over processes (seconds per step; minor faults per step; peak RSS):")
    for impl in impls:
        med = {m: statistics.median(r[impl]["s"] for r in results[m]) for m in results}
        flt = {m: statistics.median(r[impl]["faults"] for r in results[m]) for m in results}
        print(f"  {impl:9s} off {med['off']:.3f} s ({flt['off']:.0f})  on {med['on']:.3f} s ({flt['on']:.0f})"
              f"  -> {med['off'] / med['on']:.2f}x faster with the settings")
        setup = {m: statistics.median(r[impl]["setup"] for r in results[m]) for m in results}
        print(f"  {impl:9s} setup (compile / warm-up) off {setup['off']:.1f} s, on {setup['on']:.1f} s")
    rss = {m: statistics.median(r["maxrss_gib"] for r in results[m]) for m in results}
    print(f"  peak RSS off {rss['off']:.2f} GiB, on {rss['on']:.2f} GiB")


if __name__ == "__main__":
    main()
