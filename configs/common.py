"""Shared defaults for every config (not a config itself: no get_config).

Sections -> who reads them (typed views in sgf_jax.training.task / sgf_jax.config):
  data       -> the grain pipeline (sgf_jax.data.pipeline) and the transform chain
  model.*    -> PoseNetConfig, VoxelNetConfig, GraFormerConfig, ShapeGraFormerConfig
  loss       -> loss weights of both stages
  optim      -> sgf_jax.training.optim.OptimConfig
  train      -> durations (steps), checkpoints, init_from
  eval       -> the final validation
All durations are optimizer steps (``train.duration_unit='epochs'`` converts in sgf_jax.config).
"""

import ml_collections


def base(pose_grid: int = 88, shape_grid: int = 44) -> ml_collections.ConfigDict:
    """The paper's settings (SPEC 1-6): 88^3 input, 44^3 heatmaps / shapes, cube 200 mm, Adam 1e-3."""
    c = ml_collections.ConfigDict()
    c.seed = 0
    # PRNG implementation for every key of the run. 'rbg' (XLA's RngBitGenerator) compiles the
    # parameter initialisers 3-4x faster than 'threefry2x32' on XLA:CPU (tiny PoseNet jit(init):
    # 9.9 s -> 3.0 s, benchmarks/init_compile.py); 'threefry2x32' is JAX's default.
    c.prng_impl = "rbg"
    c.config_spec = ""  # filled by the loader with 'configs/FILE.py:variant'

    c.data = ml_collections.ConfigDict()
    c.data.source = "synth"
    c.data.root = ""  # dataset root for ho3d / dexycb
    c.data.train_split = "train"
    c.data.val_split = "val"
    c.data.pose_grid = pose_grid
    c.data.shape_grid = shape_grid
    c.data.cube_mm = 200.0
    c.data.batch_size = 32
    c.data.num_train = 100_000  # synth: frames in the training split (for epochs / the sampler)
    c.data.num_val = 1_000
    c.data.workers = 4
    c.data.augment = True
    c.data.image_height = 480
    c.data.image_width = 640
    c.data.hand_model = "procedural"  # 'procedural' | 'mano'
    c.data.mano_path = ""
    c.data.sphere_level = 4  # object template: icosphere level (4 -> 2562 vertices)
    c.data.sphere_iters = 2000  # synth: iterations of the sphere-to-object registration (SPEC 5)
    c.data.object_rotation = "uniform"  # synth: 'uniform' | 'fixed' (objects in their model frame)
    c.data.on_empty = "skip"  # too few points in the crop: "skip" | "raise" | "keep" (predict anyway;
    # evaluate --ho3d-submission switches to "keep": the challenge scores every frame)
    # real datasets (sgf_jax.data.ho3d / dexycb settings; docs/datasets.md)
    c.data.models_dir = ""  # YCB models; '' -> HO-3D ROOT/../YCB_Video_Models/models, DexYCB ROOT/models
    c.data.on_bad_frame = "skip"  # 'skip' (counted and logged) | 'raise'
    c.data.valid_every = 10  # HO-3D: every N-th sorted training sequence is the validation split
    c.data.valid_sequences = ""  # HO-3D: comma-separated sequences for validation (overrides valid_every)
    c.data.left_hands = "mirror"  # DexYCB: 'mirror' | 'keep' | 'skip'

    c.model = ml_collections.ConfigDict()
    c.model.dtype = "float32"  # compute dtype: 'float32' | 'bfloat16' (parameters stay float32)
    c.model.conv_impl = "auto"
    c.model.posenet = ml_collections.ConfigDict({"width": 1.0})
    c.model.voxelnet = ml_collections.ConfigDict({"width": 1.0})
    c.model.graformer = ml_collections.ConfigDict({  # -> GraFormerConfig (all three GraFormers)
        "hidden": 128, "num_layers": 5, "num_heads": 4, "cheb_k": 2, "dropout": 0.25,
        "attn_dropout": 0.1, "gconv_dropout": 0.1, "graphnet_adjacency": "identity",
        "graph_impl": "auto", "attention_block": 1024, "attention_impl": "auto"})
    c.model.shape = ml_collections.ConfigDict({  # -> ShapeGraFormerConfig (the ablation switches)
        "use_vd": True, "use_fv": True, "use_voxel_shape": True, "use_gcn": True,
        "use_transformer": True, "hand_only": False, "refine": True, "refine_stop_gradient": False,
        "node_sum": True,
        "fv_reduce": 8, "fv_features": 256, "shape_features": 128, "shape_width": 8})
    c.model.gt_heatmaps = False  # SPEC 3: VoxelNet may see ground-truth heatmaps in training

    c.loss = ml_collections.ConfigDict()
    c.loss.heatmap = 1.0
    c.loss.voxel = 1.0
    c.loss.voxel_pos_weight = 10.0
    c.loss.vertex = 1.0
    c.loss.contact = 0.0  # > 0 adds the contact loss (attraction + repulsion) in stage 2
    c.loss.obj_chamfer = 0.0  # > 0 adds a Chamfer term on the object vertices (not the paper's)

    c.optim = ml_collections.ConfigDict({"lr": 1e-3, "schedule": "constant", "warmup_steps": 0,
                                         "clip_norm": 0.0, "b1": 0.9, "b2": 0.999, "eps": 1e-8,
                                         "weight_decay": 0.0})

    c.train = ml_collections.ConfigDict()
    c.train.stages = ("pose", "shape")
    c.train.duration_unit = "steps"
    c.train.pose_steps = 60_000
    c.train.shape_steps = 60_000
    c.train.log_every = 100
    c.train.checkpoint_every = 2_000
    c.train.eval_every = 5_000  # also validate every N steps while training (0: only at the end)
    c.train.keep_checkpoints = 3
    # gradient accumulation: each step's data.batch_size examples as this many micro-batches run
    # one after another (the memory of one; one optimizer update of their mean gradient;
    # BatchNorm's statistics per micro-batch). data.batch_size must be a multiple of it times the
    # device count
    c.train.accumulate = 1
    c.train.async_checkpoint = False
    # resuming from a checkpoint whose data position this run cannot take up (another process
    # count, data.workers, seed, split or source): 'stop' (naming what differs) | 'restart'
    # (restore the model and optimizer; a new data stream, numbered by the step, draws another
    # order and augmentation from the seed and that step, and the checkpoints after record it)
    c.train.on_data_mismatch = "stop"
    c.train.compilation_cache = "default"  # $SGF_JAX_CACHE/xla (unset: ~/.cache/sgf_jax/xla); '' = off; or a folder
    c.train.init_from = ""  # another run's workdir: start from its checkpointed modules
    c.train.init_from_modules = ()  # () = every module both models share

    c.eval = ml_collections.ConfigDict()
    c.eval.split = "val (unseen objects)"  # the validation log line's label (dataset configs set theirs)
    c.eval.batch_size = 32
    c.eval.num_batches = 32
    c.eval.baseline_batches = 8
    return c


# The paper's ablations (Table 3 and Table 1 rows): variant name -> overrides.
ABLATIONS = {
    "full": {},
    "no_vd": {"model.shape.use_vd": False},
    "no_fv": {"model.shape.use_fv": False},
    "no_voxel_shape": {"model.shape.use_voxel_shape": False},
    "no_gcn": {"model.shape.use_gcn": False},
    "no_transformer": {"model.shape.use_transformer": False},
    "hand_only": {"model.shape.hand_only": True, "model.shape.refine": False},
    "hand_only_refine": {"model.shape.hand_only": True, "model.shape.refine": True},
    "no_refine": {"model.shape.refine": False},
    "refine": {"model.shape.refine": True},
    "contact": {"loss.contact": 1.0},
}


def apply_ablation(c: ml_collections.ConfigDict, name: str) -> ml_collections.ConfigDict:
    """Apply ablation ``name`` (see ABLATIONS) in place."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r}; valid: {sorted(ABLATIONS)}")
    for key, value in ABLATIONS[name].items():
        node = c
        *path, leaf = key.split(".")
        for p in path:
            node = node[p]
        node[leaf] = value
    return c


def split_variant(variant: str, default: str) -> tuple[str, str]:
    """'paper' -> ('paper', 'full'); 'paper,no_gcn' -> ('paper', 'no_gcn'); 'no_gcn' -> (default, 'no_gcn')."""
    parts = [p for p in (variant or default).split(",") if p]
    size = default
    abl = "full"
    for p in parts:
        if p in ABLATIONS:
            abl = p
        else:
            size = p
    return size, abl
