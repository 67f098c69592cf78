"""Evaluate a trained workdir (python -m sgf_jax.evaluate).

    python -m sgf_jax.evaluate --workdir W [--config FILE[:variant]] [--config.KEY=V ...]
        [--split val] [--step N] [--batch-size 8] [--max-batches N] [--ho3d-submission OUT]

Restores the latest checkpoint, predicts over the split and prints the paper's metrics: hand J err
(joints from the predicted mesh and from PoseNet) and V err, object V err overall and per object
(cm), voxel IoU. Writes W/eval_<split>.json and W/eval_<split>.png (predictions vs ground truth).
--ho3d-submission OUT (HO-3D evaluation split) writes OUT/pred.json and OUT/pred.zip; on DexYCB the
S1 scores (absolute / root-relative / Procrustes MPJPE in mm, AUC) are added and --dexycb-results
FILE writes the dex-ycb-toolkit results file (one line per image id, 63 numbers in mm).
Exit status: 0; 1 when an output file could not be written (a full disk: the metrics are still
printed, each such file is named, the others are written); 2 when nothing was evaluated.
"""
from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sgf_jax.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", required=True)
    p.add_argument("--config", help="config FILE[:variant] (default: the workdir's saved config)")
    p.add_argument("--split", default=None, help="split to evaluate (default: config.data.val_split)")
    p.add_argument("--step", type=int)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--max-batches", type=int)
    p.add_argument("--picture-rows", type=int, default=4)
    p.add_argument("--ho3d-submission", help="write pred.json + pred.zip for the HO-3D challenge here")
    p.add_argument("--dexycb-results", help="write the dex-ycb-toolkit HPE results file (DexYCB S1) here")
    a, rest = p.parse_known_args(argv)

    import flax

    from sgf_jax import runtime
    from sgf_jax.evaluate import runner

    runtime.setup_logging(stream=sys.stderr, force=False)  # stdout: the table and the JSON line
    try:
        config = runner.resolve_config(a.workdir, a.config, rest, a.step)
        runtime.enable_compilation_cache(config.train.get("compilation_cache", ""))  # as the run had it
        settings = runner.EvalSettings(split=a.split or config.data.val_split, batch_size=a.batch_size,
                                       max_batches=a.max_batches, picture_rows=a.picture_rows,
                                       ho3d_submission=a.ho3d_submission, dexycb_results=a.dexycb_results)
        summary = runner.run(config, a.workdir, settings, a.step)
    except (OSError, ValueError, RuntimeError) as e:  # a file or folder it cannot read or write
        print(f"error: {e}", file=sys.stderr)
        return 2
    except flax.errors.ScopeParamShapeError as e:  # a --config whose model is not the trained one
        print(f"error: the checkpoint in {a.workdir} does not fit this config's model (a --config "
              f"or override that changes the model?): {e}", file=sys.stderr)
        return 2
    print(runner.format_table(summary))
    if "dexycb_s1" in summary:
        for name, r in summary["dexycb_s1"].items():
            print(f"DexYCB S1 {name:<14} MPJPE {r['mpjpe']:8.2f} mm   AUC {r['auc']:.3f}")
    print(json.dumps(runner.json_safe({k: v for k, v in summary.items()
                                       if k != "obj_v_err_cm_per_object"})))
    for path, reason in summary.get("not_written", {}).items():  # the numbers above are complete
        print(f"error: could not write {path}: {reason}", file=sys.stderr)
    return 1 if summary.get("not_written") else 0


if __name__ == "__main__":
    from sgf_jax import runtime

    runtime.reexec_with_thp()  # as training: XLA's per-batch buffers fault in 2 MiB pages (runtime.py)
    sys.exit(main())
