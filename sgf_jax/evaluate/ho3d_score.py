"""Score an HO-3D challenge submission offline.

    python -m sgf_jax.evaluate.ho3d_score PRED_DIR GT_DIR OUT_DIR

PRED_DIR/pred.json = [xyz_list, verts_list]; GT_DIR/evaluation_xyz.json and evaluation_verts.json
(the released evaluation ground truth, same format). Writes OUT_DIR/scores.txt with the official
script's keys and units (errors in cm, AUC and F-scores in [0, 1]).
"""
from __future__ import annotations

import argparse
import sys

from sgf_jax.evaluate.ho3d import format_scores, score_dirs


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sgf_jax.evaluate.ho3d_score", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("pred_dir")
    p.add_argument("gt_dir")
    p.add_argument("out_dir")
    p.add_argument("--set-name", default="evaluation", help="ground-truth file prefix (default evaluation)")
    a = p.parse_args(argv)
    try:
        scores = score_dirs(a.pred_dir, a.gt_dir, a.out_dir, a.set_name)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_scores(scores), end="")
    print(f"scores written to {a.out_dir}/scores.txt")
    return 0


if __name__ == "__main__":
    sys.exit(main())
