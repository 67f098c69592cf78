"""The hand-object task: what the generic loop needs to know about ShapeGraFormer and its data.

A task provides (all the loop calls; a stand-in in tests/training has the same methods):
  trained_modules(stage) -> top-level parameter names trained in that stage
  train_iterator(batch, shard, count, stream=0) / val_iterator(batch, shard, count) ->
    grain-checkpointable batch iterators; `stream` numbers the training stream (0: the run's
    own; a restarted one draws another order: data.pipeline.stream_seed)
  example_batch(batch) -> one host batch (numpy) for shapes
  init(rng, batch) -> variables;  loss(variables, batch, rng, stage) -> (loss, (metrics, batch_stats))
  evaluate(variables, batch, stage) -> (per-example errors (B,) in mm, predictions (B, ...))
  baseline(val_batches, stage) -> the same errors of the mean training prediction
  picture(predictions, host_batch, stage, path) -> path of a PNG (or None), from evaluate's output
  model_assets (optional attribute) -> {name: array} saved with every checkpoint (here: the
    templates, faces and joint regressor the model is built from, so that `build_model(config,
    assets)` rebuilds it for export without the dataset)
Typed views: the ConfigDict sections become PoseNetConfig, VoxelNetConfig, ShapeGraFormerConfig,
DataConfig and TransformConfig here, and nowhere else.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from sgf_jax.config import ConfigError, view
from sgf_jax.io.files import DataFileError

log = logging.getLogger("sgf_jax.train")

TRAINED = {"pose": ("posenet",), "shape": ("voxelnet", "sgf")}


def model_config(config: ml_collections.ConfigDict):
    """config.model + config.data grids -> HandObjectNetConfig (the models' frozen dataclasses)."""
    from sgf_jax.models.graformer import GraFormerConfig
    from sgf_jax.models.pipeline import HandObjectNetConfig
    from sgf_jax.models.posenet import PoseNetConfig
    from sgf_jax.models.shape_graformer import ShapeGraFormerConfig
    from sgf_jax.models.voxelnet import VoxelNetConfig

    m, d = config.model, config.data
    common = {"dtype": m.dtype, "conv_impl": m.conv_impl}
    try:
        return HandObjectNetConfig(
            posenet=view(PoseNetConfig, m.posenet, grid=d.pose_grid, **common),
            voxelnet=view(VoxelNetConfig, m.voxelnet, grid=d.shape_grid, **common),
            shape=view(ShapeGraFormerConfig, m.shape, grid=d.shape_grid,
                       graformer=view(GraFormerConfig, m.graformer, dtype=m.dtype), **common),
            gt_heatmaps=m.gt_heatmaps)
    except ValueError as err:
        raise ConfigError(f"{err} (the models' settings: model.*, their grids data.pose_grid and "
                          f"data.shape_grid)") from err


def source_kwargs(config: ml_collections.ConfigDict, split: str) -> dict:
    """Constructor arguments of the configured data source for ``split`` (a split name:
    data.train_split, data.val_split, an evaluation split). For data.source=shards, data.root is
    the folder holding one shard folder per split, as ``python -m sgf_jax.data.prepare --split S
    --out ROOT/S`` writes them."""
    d = config.data
    if d.source == "synth":
        from sgf_jax.data import synth
        cfg_cls = getattr(synth, "SynthConfig", None)
        if cfg_cls is None:
            return {}
        fields = {f.name for f in dataclasses.fields(cfg_cls)}
        wanted = {"height": d.image_height, "width": d.image_width, "seed": config.seed,
                  "sphere_level": d.sphere_level, "sphere_iters": d.sphere_iters,
                  "hand_model": d.hand_model, "num_train": d.num_train, "num_val": d.num_val,
                  "object_rotation": d.object_rotation}
        return {"synth_config": cfg_cls(**{k: v for k, v in wanted.items() if k in fields})}
    if d.source == "spheres":
        return {"num_frames": d.num_train if split == d.train_split else d.num_val,
                "width": d.image_width, "height": d.image_height}
    if d.source == "shards":
        return {"path": _shard_folder(d.root, split)}
    kwargs = {"root": d.root}
    if d.mano_path:
        kwargs["mano_path"] = d.mano_path
    from sgf_jax.data import dexycb, ho3d
    settings = {"ho3d_v2": ho3d.Ho3dSettings, "ho3d_v3": ho3d.Ho3dSettings,
                "dexycb_s1": dexycb.DexYcbSettings}.get(d.source)
    if settings is not None:  # pass the config's dataset settings that this source has
        wanted = {"models_dir": d.models_dir or None, "on_bad_frame": d.on_bad_frame,
                  "valid_every": d.valid_every,
                  "valid_sequences": tuple(x for x in d.valid_sequences.split(",") if x),
                  "left_hands": d.left_hands, "obj_level": d.sphere_level,
                  "obj_iters": d.sphere_iters, "image_hw": (d.image_height, d.image_width)}
        fields = {f.name for f in dataclasses.fields(settings)}
        kwargs.update({k: v for k, v in wanted.items() if k in fields})
    return kwargs


def _shard_folder(root: str, split: str) -> str:
    """ROOT/SPLIT, the shards of one split; errors say what data.root is for shards."""
    what = ("for data.source=shards it is the folder holding one shard folder per split, "
            "ROOT/SPLIT as `python -m sgf_jax.data.prepare --split SPLIT --out ROOT/SPLIT` writes")
    if not root:
        raise FileNotFoundError(f"shards: no root folder given (--config.data.root=DIR; {what})")
    folder = os.path.join(root, split)
    if os.path.isdir(folder):
        return folder
    if os.path.isfile(os.path.join(root, "meta.json")):
        raise ConfigError(f"data.root={root} holds the shards of one split, not a folder per split "
                          f"({what}; split {split!r} wanted)")
    have = sorted(n for n in (os.listdir(root) if os.path.isdir(root) else ())
                  if os.path.isfile(os.path.join(root, n, "meta.json")))
    raise FileNotFoundError(f"shards: no folder {folder} for split {split!r}; {root} holds shards "
                            f"of {have} (prepare --split {split} --out {folder}, or name the "
                            f"splits there with data.train_split / data.val_split)")


ICOSPHERE_LEVELS = {80: 1, 320: 2, 1280: 3, 5120: 4, 20480: 5}  # faces -> subdivision level


def _check_shard_meshes(config, train_source, val_source) -> None:
    """Shards carry their own meshes: the train and validation splits must agree (an error), and
    an object sphere level other than data.sphere_level is said (the network follows the shards)."""
    d = config.data
    for key, part in (("hand_faces", "hand"), ("obj_faces", "object")):
        a, b = (np.asarray(getattr(s, key)) for s in (train_source, val_source))
        if a.shape != b.shape or not np.array_equal(a, b):
            raise ConfigError(f"data.root={d.root}: the {part} meshes of {d.train_split!r} "
                              f"({len(a)} faces) and {d.val_split!r} ({len(b)} faces) differ; "
                              f"prepare both splits from one config")
    level = ICOSPHERE_LEVELS.get(len(train_source.obj_faces))
    if level is not None and level != d.sphere_level:
        log.warning("data.root=%s: the shards' object spheres are level %d (%d vertices), "
                    "data.sphere_level is %d: the object graph follows the shards (prepare "
                    "--config CONFIG writes the shards of a config's own data settings)",
                    d.root, level, 10 * 4 ** level + 2, d.sphere_level)


def data_configs(config, split: str, batch: int, train: bool, workers: int | None = None,
                 stream: int = 0):
    """(DataConfig, TransformConfig) of one split; ``batch`` is the global batch; ``workers``
    grain worker processes (default data.workers); ``stream`` the training data stream's number
    (`pipeline.stream_seed`: 0 = the run's own). Training repeats the split forever, shuffled
    and augmented; otherwise one pass in order (validation never counts a frame twice)."""
    from sgf_jax.data.pipeline import DataConfig, stream_seed
    from sgf_jax.data.transforms import TransformConfig

    d = config.data
    dcfg = DataConfig(source=d.source, split=split, source_kwargs=source_kwargs(config, split),
                      batch_size=batch, shuffle=train, seed=stream_seed(config.seed, stream),
                      num_epochs=None if train else 1,
                      num_workers=d.workers if workers is None else workers, drop_remainder=True)
    tcfg = TransformConfig(pose_grid=d.pose_grid, shape_grid=d.shape_grid, cube_mm=d.cube_mm,
                           augment=train and d.augment, on_empty=d.on_empty)
    return dcfg, tcfg


def _templates(source, hand_model: str):
    """(hand template (Vh,3), hand faces, object template (Vo,3), object faces, (21,Vh) regressor
    or None, fingertip vertex ids or None) of a source."""
    from sgf_jax.geometry.icosphere import icosphere
    from sgf_jax.models.pipeline import joint_regressor_21

    hand_faces = np.asarray(source.hand_faces, np.int32)
    obj_faces = np.asarray(source.obj_faces, np.int32)
    level = ICOSPHERE_LEVELS.get(len(obj_faces))
    if level is None:
        raise ValueError(f"object faces ({len(obj_faces)}) are not an icosphere's")
    obj_template, _ = icosphere(level)
    name = getattr(source, "hand_model_name", hand_model)
    if name in ("procedural", "mano") or name.startswith("mano"):
        from sgf_jax.data.sources import source_hand
        from sgf_jax.hands import get_hand_model
        hand = source_hand(source) or get_hand_model(name)
        tips = np.asarray(hand.tip_vertex_ids)
        regressor = joint_regressor_21(hand.joint_regressor, tips)
        return hand.template_verts, hand_faces, obj_template, obj_faces, regressor, tips
    nverts = int(hand_faces.max()) + 1  # a sphere stand-in hand (spheres source): no joints
    hlevel = {42: 1, 162: 2, 642: 3, 2562: 4}.get(nverts)
    return icosphere(hlevel)[0], hand_faces, obj_template, obj_faces, None, None


def model_assets(source, hand_model: str) -> dict[str, np.ndarray]:
    """The arrays HandObjectNet is built from besides the config, taken from a data source:
    'hand_template' (Vh, 3) mm, 'hand_faces', 'obj_template' (Vo, 3), 'obj_faces', and for hands
    with joints 'joint_regressor' (21, Vh) and 'tip_ids' (5,). The loop saves them with every
    checkpoint (they depend on the dataset: e.g. HO-3D's flat-hand-mean MANO template)."""
    hand_t, hand_f, obj_t, obj_f, reg, tips = _templates(source, hand_model)
    assets = {"hand_template": np.asarray(hand_t, np.float32),
              "hand_faces": np.asarray(hand_f, np.int32),
              "obj_template": np.asarray(obj_t, np.float32),
              "obj_faces": np.asarray(obj_f, np.int32)}
    if reg is not None:
        assets["joint_regressor"] = np.asarray(reg, np.float32)
        assets["tip_ids"] = np.asarray(tips, np.int32)
    return assets


REQUIRED_ASSETS = ("hand_template", "hand_faces", "obj_template", "obj_faces")


def build_model(config: ml_collections.ConfigDict, assets) -> "HandObjectNet":  # noqa: F821
    """HandObjectNet of ``config.model`` over the meshes in ``assets`` (see model_assets): no data
    source is opened, so a checkpoint's saved assets rebuild its model anywhere."""
    from sgf_jax.models.pipeline import HandObjectNet

    missing = [k for k in REQUIRED_ASSETS if k not in assets]
    if missing:
        raise ValueError(f"model assets lack {missing} (have {sorted(assets)})")
    a = {k: np.asarray(v) for k, v in assets.items()}
    return HandObjectNet(model_config(config), a["hand_template"], a["hand_faces"].astype(np.int32),
                         a["obj_template"], a["obj_faces"].astype(np.int32),
                         a.get("joint_regressor"))


class HandObjectTask:
    """HandObjectNet on the configured source (see module docstring for the protocol)."""

    def __init__(self, config: ml_collections.ConfigDict):
        from sgf_jax.data import pipeline as data_pipeline
        from sgf_jax.data import sources

        self.config = config
        self.pose_grid, self.shape_grid = config.data.pose_grid, config.data.shape_grid
        self._pipeline = data_pipeline
        negative = [f"loss.{k}={v}" for k, v in config.loss.items() if v < 0]
        if negative:
            raise ConfigError(f"{', '.join(negative)}: loss weights must be >= 0")
        d = config.data
        try:  # the data settings: the sources and transforms check their own (messages name them)
            self.train_source, self.val_source = (
                sources.make_source(d.source, split, **source_kwargs(config, split))
                for split in (d.train_split, d.val_split))
            for split, train in ((d.train_split, True), (d.val_split, False)):
                data_configs(config, split, d.batch_size, train)
        except DataFileError:  # a corrupt list, YAML, pickle or mesh: its message names the file
            raise
        except ValueError as err:
            raise ConfigError(f"{err} (the data settings: data.*)") from err
        for split, src, needed in ((d.train_split, self.train_source, True),
                                   (d.val_split, self.val_source, config.eval.num_batches > 0)):
            if needed and len(src) == 0:
                raise ConfigError(f"data source {d.source!r}, split {split!r}: no frames "
                                  f"(data.num_train / data.num_val, or the dataset's frame list)")
        if d.source == "shards":
            _check_shard_meshes(config, self.train_source, self.val_source)
        self.model_assets = model_assets(self.train_source, d.hand_model)
        self._set_model(config)

    def _set_model(self, config):
        a = self.model_assets
        self.tip_ids = a.get("tip_ids")
        self.hand_faces, self.obj_faces = a["hand_faces"], a["obj_faces"]
        self.cfg = model_config(config)
        self.model = build_model(config, a)
        self.has_joint_regressor = "joint_regressor" in a
        self.loss_cfg = config.loss

    def with_model_config(self, config: ml_collections.ConfigDict) -> "HandObjectTask":
        """A copy of this task (same data sources and meshes) whose model and losses follow
        ``config`` (e.g. another dtype or attention block size); the sources are not reopened."""
        import copy
        other = copy.copy(self)
        other.config = config
        other._set_model(config)
        return other

    # ---------------------------------------------------------------- protocol
    def trained_modules(self, stage: str) -> tuple[str, ...]:
        return TRAINED[stage]

    def _iterator(self, source, split, batch, shard, count, train, workers=None, stream=0):
        dcfg, tcfg = data_configs(self.config, split, batch * count, train, workers, stream)
        return self._pipeline.make_iterator(dcfg, tcfg, source=source, shard=(shard, count))

    def train_iterator(self, batch, shard, count, stream=0):
        return self._iterator(self.train_source, self.config.data.train_split, batch, shard, count,
                              True, stream=stream)

    def val_iterator(self, batch, shard, count):
        return self._iterator(self.val_source, self.config.data.val_split, batch, shard, count,
                              False)

    def example_batch(self, batch):  # one frame: read in-process, no worker processes to start
        it = self._iterator(self.train_source, self.config.data.train_split, 1, 0, 1, False, 0)
        ex = next(it)
        it.close()
        return {k: np.repeat(v, batch, axis=0) for k, v in ex.items()}

    def _device(self, batch):
        from sgf_jax.data.device import expand_batch
        return expand_batch(batch, self.pose_grid, self.shape_grid)

    def init(self, rng, batch):
        """All networks' variables; a run without stage 'shape' builds PoseNet's only (a much
        smaller program to compile; a later shape run takes it over with train.init_from)."""
        from sgf_jax.models import pipeline
        if "shape" in self.config.train.stages:
            return dict(pipeline.init(self.model, rng, self._device(batch)))
        p, d = jax.random.split(rng)
        return dict(self.model.init({"params": p, "dropout": d}, self._device(batch), train=False,
                                    stage="pose"))

    def loss(self, variables, batch, rng, stage):
        from sgf_jax.models import pipeline
        b = self._device(batch)
        out, stats = pipeline.apply(self.model, variables, b, train=True, stage=stage, rng=rng)
        terms = stage_losses(out, b, stage, self.loss_cfg, self.cfg.shape, self.obj_faces,
                             self.tip_ids)
        total = sum(w * v for w, v in terms.values())
        return total, ({k: v for k, (_, v) in terms.items()}, stats)

    def evaluate(self, variables, batch, stage):
        from sgf_jax.geometry import boxes
        from sgf_jax.geometry.heatmaps import decode
        from sgf_jax.models import pipeline
        b = self._device(batch)
        half = b["cube"][:, None] / 2.0  # (B, 1) mm per cube unit

        def err(pred, gt):  # (B, N, 3) cube frame -> (B,) mean Euclidean distance in mm
            return jnp.linalg.norm(pred.astype(jnp.float32) - gt, axis=-1).mean(-1) * half[:, 0]

        def corner_errs(pred):  # in the dataset's corner order, and up to the box's half turns
            return {"obj_corner_err_mm": err(pred, b["corners"]),
                    "obj_corner_err_sym_mm": boxes.symmetric_corner_error(
                        b["corners"], pred.astype(jnp.float32)) * half[:, 0]}

        if stage == "pose":
            out, _ = pipeline.apply(self.model, variables, b, train=False, stage="pose")
            pred = {"hand_joints_posenet": decode(out["hm_hand"]), "obj_corners": decode(out["hm_obj"])}
            return {"posenet_j_err_mm": err(pred["hand_joints_posenet"], b["joints"]),
                    **corner_errs(pred["obj_corners"])}, pred
        pred = self.model.apply(variables, b["vd_pose"], b["vd_shape"], method=type(self.model).infer)
        res = {"posenet_j_err_mm": err(pred["hand_joints_posenet"], b["joints"]),
               **corner_errs(pred["obj_corners"]),
               "hand_v_err_mm": err(pred["hand_verts"], b["hand_verts"])}
        if "hand_joints" in pred:
            res["hand_j_err_mm"] = err(pred["hand_joints"], b["joints"])
        if "obj_verts" in pred:
            res["obj_v_err_mm"] = err(pred["obj_verts"], b["obj_verts"])
            res["obj_chamfer_mm"] = _chamfer(pred["obj_verts"].astype(jnp.float32),
                                             b["obj_verts"]) * half[:, 0]
        return res, pred

    def baseline(self, val_batches, stage):
        """Errors (mm) of predicting the mean training shape / pose (cube frame) for every frame."""
        from sgf_jax.geometry import boxes
        it = self.train_iterator(self.config.eval.batch_size, 0, 1)
        keys = {"joints": ("posenet_j_err_mm", "hand_j_err_mm"), "corners": ("obj_corner_err_mm",),
                "hand_verts": ("hand_v_err_mm",), "obj_verts": ("obj_v_err_mm",)}
        sums = {k: 0.0 for k in keys}
        n = 0
        for _ in range(max(1, self.config.eval.baseline_batches)):
            tb = next(it)
            for k in keys:
                sums[k] = sums[k] + tb[k].sum(0)
            n += len(tb["joints"])
        it.close()
        out = {}
        for k, names in keys.items():
            mean = sums[k] / n
            errs = np.concatenate([np.linalg.norm(vb[k] - mean, axis=-1).mean(-1) * vb["cube"] / 2
                                   for vb in val_batches])
            for name in names:
                out[name] = float(errs.mean())
        mean = sums["corners"] / n
        out["obj_corner_err_sym_mm"] = float(np.concatenate([
            boxes.symmetric_corner_error(np.asarray(vb["corners"], np.float64), mean) * vb["cube"] / 2
            for vb in val_batches]).mean())
        mean = sums["obj_verts"] / n
        out["obj_chamfer_mm"] = float(np.concatenate([
            np.asarray(_chamfer(np.broadcast_to(mean, vb["obj_verts"].shape), vb["obj_verts"]))
            * vb["cube"] / 2 for vb in val_batches]).mean())
        return out

    def picture(self, pred, batch, stage, path):
        """PNG of the first example: ``pred`` = evaluate's predictions for ``batch`` (host arrays)."""
        from sgf_jax.training.pictures import prediction_figure
        from sgf_jax.geometry.voxels import unpack_bits
        pred = {k: np.asarray(v[0], np.float32) for k, v in pred.items()}
        gt = {k: np.asarray(batch[k][0]) for k in ("joints", "corners", "hand_verts", "obj_verts")}
        vd = np.asarray(unpack_bits(np.asarray(batch["vd_shape"][0]), self.shape_grid))
        return prediction_figure(pred, gt, vd, self.hand_faces, self.obj_faces, Path(path))


def _chamfer(a, b):
    """(B, N, 3), (B, M, 3) -> (B,) order-blind surface distance in the inputs' units: the mean
    distance of each point to the other set's nearest, averaged over both directions (evaluate's
    object Chamfer metric). No (B, N, M) array in memory (losses.nearest_points)."""
    from sgf_jax.models.losses import nearest_points
    a, b = jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)
    near = lambda x, y: jnp.linalg.norm(x - nearest_points(x, y), axis=-1).mean(1)
    return 0.5 * (near(a, b) + near(b, a))


def stage_losses(out: dict, b: dict, stage: str, w: ml_collections.ConfigDict, shape_cfg,
                 obj_faces=None, tip_ids=None) -> dict:
    """{name: (weight, value)} of one stage's loss terms (paper Sec. III-F, SPEC 6).

    pose: heatmap MSE (hand + object). shape: weighted voxel BCE, per-part vertex MSE of the
    first-stage and refined vertices (hand terms masked by 'has_hand'), optional contact loss and
    object Chamfer term (loss.obj_chamfer, not in the paper: see losses.vertex_chamfer).
    """
    from sgf_jax.models import losses

    if stage == "pose":
        return {"heatmap": (w.heatmap, losses.heatmap_mse(out["hm_hand"], b["hm_hand"])
                            + losses.heatmap_mse(out["hm_obj"], b["hm_obj"]))}
    hand_mask = b.get("has_hand")
    terms = {"voxel": (w.voxel, losses.voxel_bce(out["voxel_logits"], b["vox"], w.voxel_pos_weight))}
    for suffix in ("", "_refined"):
        if "hand_verts" + suffix in out:
            terms["hand" + suffix] = (w.vertex, losses.vertex_mse(out["hand_verts" + suffix],
                                                                  b["hand_verts"], hand_mask))
        if "obj_verts" + suffix in out and not shape_cfg.hand_only:
            terms["obj" + suffix] = (w.vertex, losses.vertex_mse(out["obj_verts" + suffix],
                                                                 b["obj_verts"]))
            if w.obj_chamfer > 0:
                terms["obj_chamfer" + suffix] = (w.obj_chamfer, losses.vertex_chamfer(
                    out["obj_verts" + suffix], b["obj_verts"]))
    if w.contact > 0 and not shape_cfg.hand_only:
        if tip_ids is None:
            raise ValueError("loss.contact > 0 needs a hand model with fingertip vertex ids")
        suffix = "_refined" if "hand_verts_refined" in out else ""
        attraction, repulsion = losses.contact_loss(out["hand_verts" + suffix],
                                                    out["obj_verts" + suffix], obj_faces, tip_ids,
                                                    mask=hand_mask)
        terms["contact_attraction"] = (w.contact, attraction)
        terms["contact_repulsion"] = (w.contact, repulsion)
    return terms


def build_task(config: ml_collections.ConfigDict) -> HandObjectTask:
    return HandObjectTask(config)


def trained_stage(variables) -> str:
    """'shape' for variables of every network, 'pose' for a train.stages=pose run's (PoseNet's
    only: HandObjectTask.init builds no more)."""
    return "shape" if "voxelnet" in variables["params"] else "pose"


def restore_model(workdir, step: int | None = None, config: ml_collections.ConfigDict | None = None):
    """(config, variables, assets, model) of WORKDIR's latest good checkpoint (or ``step``): the
    model is rebuilt from the checkpoint's own meshes (model_assets saved with it), so it is the
    trained model whatever the data source or the object cache now hold, and no dataset is opened.
    ``config`` (default: the checkpoint's) chooses the model config. Checkpoints written before
    assets were saved fall back to opening the configured data source for the meshes."""
    from sgf_jax.training import checkpointing

    saved_config, variables, assets = checkpointing.restore_model(workdir, step)
    config = config or saved_config
    if assets is None:
        log.warning("the checkpoint in %s has no model assets (written by an older sgf_jax): "
                    "opening data source %r for the meshes", workdir, config.data.source)
        assets = build_task(config).model_assets
    return config, variables, assets, build_model(config, assets)
