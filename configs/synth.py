"""Synthetic hand-object scenes (built in, no download): the default training config.

Commands:
  python -m sgf_jax.train                                   # = --config configs/synth.py:tiny
  python -m sgf_jax.train --config configs/synth.py:paper --workdir runs/synth_paper
  python -m sgf_jax.train --config configs/synth.py:paper,no_gcn   # any ablation of common.ABLATIONS

Variants:
  tiny  (default) 32^3 input, 16^3 heatmaps / shapes, PoseNet / VoxelNet at half width, one
        64-wide GraFormer layer, an icosphere-2 object (162 vertices), a 160 x 120 depth image,
        batch 4, 500 PoseNet steps + 400 shape steps. Measured on a 2-core CPU from a fresh home
        (object registration, the C++ kernels' build and compiles included; session 14, AMD EPYC):
        5 min 28 s wall; on 64 held-out frames of unseen objects PoseNet hand J err 43.2 mm vs
        76.0 mm for the mean pose, hand V err 51.3 vs 72.5 mm, object V err 50.6 vs 57.4 mm
        (meshes still collapsed toward their centres; object corners 103 vs 93 mm, worse than
        the mean). 1600 more shape steps open the hand up (hand V err 52 -> 40 mm) but not the
        randomly turned objects (50 -> 46 mm): README, below the table of errors.
  paper the paper's sizes (88^3 / 44^3, sphere 2562, d=128 x 5 layers, refinement on), for a GPU.
Append ',ABLATION' for an ablation row (no_vd, no_fv, no_voxel_shape, no_gcn, no_transformer,
hand_only, hand_only_refine, no_refine, contact).
"""

import common


def get_config(variant: str = "tiny"):
    size, ablation = common.split_variant(variant, "tiny")
    if size == "paper":
        c = common.base(88, 44)
        c.data.batch_size = 32
        c.eval.batch_size = 32
    elif size == "tiny":
        c = common.base(32, 16)
        c.data.batch_size = 4
        c.data.num_train = 20_000
        c.data.num_val = 256
        c.data.workers = 0
        c.data.image_height = 120
        c.data.image_width = 160
        c.data.sphere_level = 2
        c.data.sphere_iters = 200  # registration iterations (cached in ~/.cache/sgf_jax)
        c.model.posenet.width = 0.5
        c.model.voxelnet.width = 0.5
        c.model.graformer.hidden = 64
        c.model.graformer.num_layers = 1
        c.model.graformer.num_heads = 4
        c.model.graformer.dropout = 0.0
        c.model.shape.fv_features = 64
        c.model.shape.shape_features = 32
        c.optim.warmup_steps = 10
        c.optim.schedule = "cosine"
        c.train.pose_steps = 500
        c.train.shape_steps = 400
        c.train.log_every = 10
        c.train.checkpoint_every = 50
        c.train.eval_every = 0  # validated once, at the end
        c.eval.batch_size = 8
        c.eval.num_batches = 8
        c.eval.baseline_batches = 8
    else:
        raise ValueError(f"configs/synth.py: unknown variant {size!r} (valid: tiny, paper, "
                         f"optionally with ',ABLATION': {sorted(common.ABLATIONS)})")
    c.data.source = "synth"
    return common.apply_ablation(c, ablation)
