"""Settings of the synthetic hand-object frame generator."""
import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class SynthConfig:
    """Everything that defines the synthetic data; a frame is a pure function of this + index.

    Camera: HO-3D-like intrinsics given at 640 x 480 (fx = fy = 614, cx = 320, cy = 240) and
    scaled to (width, height), so a smaller image sees the same field of view.
    Splits: 'train' draws SEEN objects, 'val' and 'test' the UNSEEN ones (by default); each split
    has its own seed stream (seed, split code, index).
    """
    seed: int = 0
    width: int = 640
    height: int = 480
    fx: float = 614.0
    fy: float = 614.0
    cx: float = 320.0
    cy: float = 240.0
    num_train: int = 100_000
    num_val: int = 500
    num_test: int = 2_000
    train_objects: str = "seen"  # 'seen' | 'unseen' | 'all'
    val_objects: str = "unseen"
    test_objects: str = "unseen"
    hand_model: str = "procedural"
    # object ground truth in sphere topology
    sphere_level: int = 4  # 2562 vertices (paper); tests 2 or 3
    sphere_iters: int = 2000  # registration iterations (paper 2000)
    sphere_method: str = "register"  # 'register' (SPEC 5) | 'project' (interim mapping)
    # scene
    object_rotation: str = "uniform"  # 'uniform': any orientation | 'fixed': the model frame's (a
    # sanity mode for the object branch: its vertices then sit where the shape alone says)
    distance_mm: tuple = (300.0, 800.0)  # object centre depth range
    lateral_frac: float = 0.25  # |x|, |y| of the object centre <= lateral_frac * depth
    shape_std: float = 1.0  # hand shape betas ~ N(0, shape_std), clipped to +-2.5
    loose_fraction: float = 0.2  # share of looser or no-contact grasps
    pose_noise_deg: float = 3.0  # Gaussian noise on the closed finger angles
    palm_gap_mm: tuple = (0.0, 4.0)  # palm-to-surface gap before closing
    max_close_steps: int = 40
    contact_tol_mm: float = 0.5  # a finger link stops when it enters the object deeper than this
    # depth sensor
    noise_std_mm: float = 1.5  # Gaussian depth noise
    edge_threshold_mm: float = 15.0  # a jump larger than this to a neighbour marks a depth edge
    edge_drop_prob: float = 0.6  # chance that an edge pixel is missing
    grazing_deg: float = 80.0  # missing beyond this angle of incidence (linear ramp 10 deg before)
    dropout_prob: float = 0.002  # random missing pixels
    max_range_mm: float = 1500.0
    table_prob: float = 0.3  # share of frames with a table plane below hand and object
    noise: bool = True  # False: a clean depth image (tests, debugging)

    def intrinsics(self):
        """-> (3, 3) float32 K scaled from 640 x 480 to (width, height)."""
        sx, sy = self.width / 640.0, self.height / 480.0
        return np.array([[self.fx * sx, 0.0, self.cx * sx], [0.0, self.fy * sy, self.cy * sy],
                         [0.0, 0.0, 1.0]], np.float32)

    def split_size(self, split):
        return {"train": self.num_train, "val": self.num_val, "test": self.num_test}[split]

    def split_objects(self, split):
        return {"train": self.train_objects, "val": self.val_objects,
                "test": self.test_objects}[split]


SPLIT_CODES = {"train": 0, "val": 1, "test": 2}
