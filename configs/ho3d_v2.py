"""HO-3D v2 (licensed download; see SPEC 7): the paper's settings.

Command:
  python -m sgf_jax.train --config configs/ho3d_v2.py --config.data.root=/data/HO3D_v2 \
      --config.data.mano_path=/data/mano/MANO_RIGHT.pkl --workdir runs/ho3d_v2
  variants: ':full' (default, refinement on) or any ablation row (':no_vd', ':no_fv',
  ':no_voxel_shape', ':no_gcn', ':no_transformer', ':hand_only', ':hand_only_refine',
  ':no_refine', ':contact').
Should reach (paper Table 1, HO-3D v2 evaluation split): hand J err 2.27 cm / V err 2.20 cm
(hand-object, with contact loss); hand only, no refinement 2.13 / 2.07 cm. Score the evaluation split with
python -m sgf_jax.evaluate --workdir runs/ho3d_v2 --ho3d-submission OUT (the official server).
"""

import common


def get_config(variant: str = "full"):
    c = common.base(88, 44)
    c.data.source = "ho3d_v2"
    c.data.hand_model = "mano"
    c.data.train_split = "train"
    c.data.val_split = "valid"
    c.eval.split = "valid (held-out training sequences)"  # the validation log line's label
    c.data.num_train = 66_034
    c.data.image_height = 480
    c.data.image_width = 640
    return common.apply_ablation(c, variant or "full")
