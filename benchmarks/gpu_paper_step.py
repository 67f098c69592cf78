"""GPU: the paper config's stage-1 (PoseNet) and stage-2 (VoxelNet + ShapeGraFormer) train steps in
float32 and bfloat16: examples/s, peak device memory and model FLOP utilisation (issue 8 item 4).

    python benchmarks/gpu_paper_step.py --out /tmp/gpu_step.jsonl          # at most --budget (520 s)
    python benchmarks/gpu_paper_step.py --batch 16 --steps 5 --peak-tflops 989

Each (stage, dtype) runs benchmarks/train_step.py in its own process (so each peak-memory figure
is that step's own), with conv_impl 'auto' (cuDNN's native 3D convolution on GPU) and the paper
config (configs/synth.py:paper: 88^3 / 44^3 grids, batch 32). FLOPs per step are XLA's count of
the step as lowered, without the blocked attention's recompute (benchmarks/train_step.py), so
MFU = FLOPs / step time / the chip's dense peak at that dtype (float32 against the TF32
tensor-core peak, which XLA uses for float32 convolutions and matmuls by default on Ampere and
later; the plain FP32 peak is printed too). A per-process timeout and a
total --budget keep the whole run inside one 10-minute device call (bfloat16 runs first).
On a lent machine whose image lacks packages, run it through benchmarks/gpu_run.sh.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

# Dense peak TFLOP/s per chip: (bf16, tf32, fp32 non-tensor). SXM parts; NVIDIA data sheets.
PEAKS = {
    "H100": (989.0, 494.7, 66.9),
    "H200": (989.0, 494.7, 66.9),
    "A100": (312.0, 156.0, 19.5),
    "L4": (121.0, 60.0, 30.3),
}


def peak_for(kind: str) -> tuple[float, float, float] | None:
    for name, peaks in PEAKS.items():
        if name.lower() in kind.lower():
            return peaks
    return None


def _keep_optimised_hlo(folder: str) -> None:
    """Of an XLA dump folder keep only the optimised module text(s), gzipped (the rest - before
    optimisation, buffer assignment, PTX, LLVM IR - is large and of little use off the device)."""
    import gzip
    import shutil
    if not os.path.isdir(folder):
        return
    for name in os.listdir(folder):
        path = os.path.join(folder, name)
        if name.endswith("after_optimizations.txt"):
            with open(path, "rb") as src, gzip.open(path + ".gz", "wb") as dst:
                shutil.copyfileobj(src, dst)
        if os.path.isdir(path):
            shutil.rmtree(path)
        else:
            os.remove(path)
    kept = sorted(os.listdir(folder))
    print(f"  optimised HLO kept: {', '.join(kept) or 'none'} in {folder}", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="/tmp/gpu_paper_step.jsonl")
    p.add_argument("--config", default="configs/synth.py:paper")
    p.add_argument("--batch", type=int, default=0, help="global batch (0: the config's, 32)")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--stages", default="pose,shape")
    p.add_argument("--dtypes", default="bfloat16,float32")
    p.add_argument("--attention", default="pallas,xla",
                   help="model.graformer.attention_impl values for the shape stage: every one in the "
                        "first dtype, the first one in the others ('pallas': the flash-attention "
                        "kernels; 'xla': XLA's blocked form, what 'auto' runs on a GPU)")
    p.add_argument("--peak-tflops", type=float, default=0.0,
                   help="override the chip's dense peak (TFLOP/s) used for every dtype")
    p.add_argument("--timeout", type=int, default=170, help="seconds per (stage, dtype) process")
    p.add_argument("--dump-hlo", default="",
                   help="keep each first-dtype step's optimised HLO (XLA's after_optimizations text, "
                        "gzipped) in this folder, for reading its fusions and kernels off the device")
    p.add_argument("--budget", type=int, default=520,
                   help="seconds for all processes together: a process gets at most what is left, and "
                        "none starts with under 30 s left (a device call may run 600 s)")
    args = p.parse_args(argv)
    here = os.path.dirname(os.path.abspath(__file__))
    if os.path.exists(args.out):
        os.remove(args.out)
    t_all = time.time()
    # dtype-major: both stages in bfloat16 (the goal's figure) before either in float32
    attentions = args.attention.split(",")
    runs = [(dtype, stage, attn) for d, dtype in enumerate(args.dtypes.split(","))
            for stage in args.stages.split(",")
            for attn in ((attentions if d == 0 else attentions[:1]) if stage == "shape" else [""])]
    for dtype, stage, attn in runs:
        left = args.budget - (time.time() - t_all)
        what = f"{stage} {dtype}" + (f" attention {attn}" if attn else "")
        if left < 30:
            print(f"  {what}: not started, {left:.0f} s of the --budget left", flush=True)
            continue
        cmd = [sys.executable, os.path.join(here, "train_step.py"), "--config", args.config,
               "--stages", stage, "--impls", "auto", "--dtype", dtype, "--steps", str(args.steps),
               "--json", args.out] + (["--batch", str(args.batch)] if args.batch else [])
        cmd += [f"model.graformer.attention_impl={attn}"] if attn else []
        print("$", " ".join(cmd), flush=True)
        timeout = min(args.timeout, left)
        env, dump = dict(os.environ), ""
        if args.dump_hlo and dtype == runs[0][0]:
            dump = os.path.join(args.dump_hlo, f"{stage}_{dtype}" + (f"_{attn}" if attn else ""))
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_dump_to={dump} --xla_dump_hlo_as_text"
                                " --xla_dump_hlo_module_re=.*train_step.*").strip()
        try:
            subprocess.run(cmd, check=False, timeout=timeout, cwd=os.path.dirname(here), env=env)
        except subprocess.TimeoutExpired:
            print(f"  {what}: over {timeout:.0f} s, stopped", flush=True)
        if dump:
            _keep_optimised_hlo(dump)
    rows = []
    if os.path.exists(args.out):
        with open(args.out) as f:
            rows = [json.loads(line) for line in f if line.strip()]
    print(f"\n{'stage':6s} {'dtype':9s} {'attn':6s} {'batch':>5s} {'step s':>8s} {'ex/s':>8s} {'peak GiB':>9s} "
          f"{'TFLOP/step':>10s} {'TFLOP/s':>8s} {'MFU':>6s}  (device: {rows[0]['device_kind'] if rows else '?'})")
    for r in rows:
        peaks = peak_for(r["device_kind"])
        tflops = (r["flops"] or 0.0) / r["step_s"] / 1e12
        peak = args.peak_tflops or (peaks and (peaks[0] if r["dtype"] == "bfloat16" else peaks[1]))
        mfu = f"{100 * tflops / peak / r['num_devices']:5.1f}%" if peak and r["flops"] else "   ?"
        extra = ""
        if peaks and r["dtype"] == "float32" and not args.peak_tflops and r["flops"]:
            extra = f"  ({100 * tflops / peaks[2] / r['num_devices']:.0f}% of plain FP32)"
        mem = r.get("device_peak") or r.get("xla_bytes") or 0
        attn = r.get("attention", "") if r["stage"] == "shape" else ""
        print(f"{r['stage']:6s} {r['dtype']:9s} {attn:6s} {r['batch']:5d} {r['step_s']:8.3f} "
              f"{r['batch'] / r['step_s']:8.1f} {mem / 2**30:9.2f} {(r['flops'] or 0) / 1e12:10.2f} "
              f"{tflops:8.1f} {mfu:>6s}{extra}")
    print(f"total {time.time() - t_all:.0f} s; goal (issue 8): >= 40% MFU in bfloat16 at the paper config")
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())
