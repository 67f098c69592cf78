"""DexYCB, split S1 (licensed download; see SPEC 7): the paper's settings.

Command:
  python -m sgf_jax.train --config configs/dexycb_s1.py --config.data.root=/data/dex-ycb \
      --config.data.mano_path=/data/mano/MANO_RIGHT.pkl --workdir runs/dexycb_s1
  variants: ':full' (default) or any ablation row (see configs/common.py ABLATIONS);
  the paper's DexYCB results are without refinement: ':no_refine'.
Should reach (paper Table 2, S1 test): root-relative hand J err 1.74 cm, V err 2.65 cm
(A2J 2.55 cm, Spurr et al. 2.27 cm).
"""

import common


def get_config(variant: str = "full"):
    c = common.base(88, 44)
    c.data.source = "dexycb_s1"
    c.data.hand_model = "mano"
    c.data.train_split = "train"
    c.data.val_split = "val"
    c.eval.split = "val (S1: an unseen subject)"  # the validation log line's label
    c.data.num_train = 407_088
    c.data.image_height = 480
    c.data.image_width = 640
    return common.apply_ablation(c, variant or "full")
