"""Evaluation of a trained workdir: restore, predict over a split, the paper's metrics, a picture.

`run(config, workdir, split, ...) -> metrics` is what `python -m sgf_jax.evaluate` calls (STYLE 12:
export.run has the same shape). The pieces are separate so tests can drive them with tiny models:
`make_predict(model)` (jittable, eval mode, adds the voxel probabilities to the model's `infer`),
`Accumulator` (numpy, per-example errors in mm -> summary in cm), `format_table`.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections import defaultdict
from typing import Any, Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np

from sgf_jax.evaluate import metrics
from sgf_jax.geometry import boxes
from sgf_jax.io.files import write_text_atomic

log = logging.getLogger("sgf_jax.evaluate")


def make_predict(model, stage: str = "shape"):
    """predict(variables, vd_pose (B,G,G,G,1), vd_shape (B,g,g,g,1)) -> model.infer's dict (cube frame)
    + 'voxel_probs' (B,g,g,g,2) (hand, object) read from VoxelNet's output in the same pass;
    stage 'pose': model.infer_pose's dict (PoseNet's joints and corners)."""
    from sgf_jax.models.voxelnet import VoxelNet

    if stage == "pose":
        return lambda variables, vd_pose, vd_shape: model.apply(
            variables, vd_pose, method=type(model).infer_pose)

    def predict(variables, vd_pose, vd_shape):
        pred, state = model.apply(variables, vd_pose, vd_shape, method=type(model).infer,
                                  capture_intermediates=lambda mdl, _: isinstance(mdl, VoxelNet))
        try:  # VoxelNet's __call__ returned (logits, F_V); captured once
            logits = state["intermediates"]["voxelnet"]["__call__"][0][0]
        except (KeyError, IndexError, TypeError):
            raise RuntimeError("make_predict: VoxelNet's output was not captured (is the "
                               "submodule still named 'voxelnet'?)") from None
        pred["voxel_probs"] = jax.nn.sigmoid(logits.astype(jnp.float32))
        return pred

    return predict


def resolve_config(workdir: str, spec: str | None, overrides: list[str], step: int | None = None):
    """--config FILE[:variant], else the workdir's saved config (WORKDIR/config.json, or the
    checkpoint's meta) over the current defaults (config.from_saved), with --config.KEY=VALUE
    overrides applied."""
    from sgf_jax import config as config_lib

    bad = [o for o in overrides if not o.startswith("--config.")]
    if bad:
        raise ValueError(f"unrecognised arguments: {' '.join(bad)}")
    saved = os.path.join(workdir, "config.json")
    if spec:
        config = config_lib.load_config(spec)
    else:
        config = None
        if os.path.isfile(saved):
            try:
                with open(saved) as f:
                    config = config_lib.from_saved(json.load(f), saved)
            except (OSError, ValueError) as err:  # e.g. written by hand and broken
                log.warning("%s does not read (%s): using the config saved with the checkpoint",
                            saved, err)
        if config is None:  # restore_model lays the checkpoint's config over the defaults too
            from sgf_jax.training import checkpointing
            config = checkpointing.restore_for_inference(workdir, step)[0]
    config.lock()
    return config_lib.apply_overrides(config, overrides)


def to_mm(x_cube: np.ndarray, center: np.ndarray, cube: np.ndarray) -> np.ndarray:
    """(B, N, 3) cube frame -> camera-frame mm with each example's center (B, 3) and cube (B,)."""
    return np.asarray(x_cube, np.float64) * (np.asarray(cube, np.float64)[:, None, None] / 2.0) \
        + np.asarray(center, np.float64)[:, None, :]


class Accumulator:
    """Per-example errors (mm) and IoUs over batches; `summary()` -> the paper's numbers (cm).

    add(batch, pred): batch = host examples (docs/interfaces.md "examples", cube frame, batched)
    with 'vox' (B,g,g,g,2) unpacked targets; pred = make_predict's outputs as numpy.
    Hand errors count only frames with has_hand (HO-3D's evaluation split has no hand mesh).
    """

    def __init__(self, object_names: dict[int, str] | None = None):
        self.errors: dict[str, list[np.ndarray]] = defaultdict(list)
        self.obj_ids: list[np.ndarray] = []
        self.object_names = object_names or {}
        self.n = 0
        self.n_hand = 0

    def add(self, batch: dict, pred: dict) -> dict[str, np.ndarray]:
        center, cube = batch["center"], batch["cube"]
        mm = lambda x: to_mm(x, center, cube)
        has_hand = np.asarray(batch.get("has_hand", np.ones(len(center), bool)), bool)
        per = {}

        def err(name, pred_key, gt_key, mask=None):
            if pred_key in pred:
                e = metrics.point_errors(mm(batch[gt_key]), mm(pred[pred_key])).mean(-1)  # (B,)
                per[name] = e if mask is None else np.where(mask, e, np.nan)

        err("hand_v_err", "hand_verts", "hand_verts", has_hand)
        err("hand_j_err", "hand_joints", "joints", has_hand)
        err("hand_j_err_posenet", "hand_joints_posenet", "joints", has_hand)
        err("obj_v_err", "obj_verts", "obj_verts")
        if "obj_verts" in pred:  # the object's surface whatever the vertex order: (gt->pred + pred->gt) / 2
            gt_o, pr_o = mm(batch["obj_verts"]), mm(pred["obj_verts"])
            per["obj_chamfer"] = np.array([np.mean([d.mean() for d in metrics.nearest_distances(g, p)])
                                           for g, p in zip(gt_o, pr_o)])
        err("obj_corner_err", "obj_corners", "corners")
        if "obj_corners" in pred:  # the same, up to the box's half turns (geometry.boxes)
            per["obj_corner_err_sym"] = boxes.symmetric_corner_error(mm(batch["corners"]),
                                                                     mm(pred["obj_corners"]))
            # share of ground-truth corners outside the cube, where no heatmap cell can hold them
            per["obj_corners_outside"] = (np.abs(np.asarray(batch["corners"])) > 1).any(-1).mean(-1)
        if "voxel_probs" in pred and "vox" in batch:
            iou = metrics.voxel_iou(pred["voxel_probs"], batch["vox"])  # (B, 2)
            per["voxel_iou_hand"] = np.where(has_hand, iou[:, 0], np.nan)
            per["voxel_iou_obj"] = iou[:, 1]
        for k, v in per.items():
            self.errors[k].append(v)
        self.obj_ids.append(np.asarray(batch["obj_id"]).reshape(-1))
        self.n += len(center)
        self.n_hand += int(has_hand.sum())
        return per

    def summary(self) -> dict[str, Any]:
        """Errors in cm (paper units), IoU in [0, 1], per-object object V err, frame counts."""
        out: dict[str, Any] = {"num_frames": self.n, "num_frames_with_hand": self.n_hand}
        for k, chunks in self.errors.items():
            v = np.concatenate(chunks)
            val = float(np.nanmean(v)) if np.any(~np.isnan(v)) else float("nan")
            unitless = k.startswith("voxel_iou") or k in UNITLESS
            out[k if unitless else f"{k}_cm"] = val if unitless else val / 10.0
        if "obj_v_err" in self.errors:
            v, ids = np.concatenate(self.errors["obj_v_err"]), np.concatenate(self.obj_ids)
            out["obj_v_err_cm_per_object"] = {
                self.object_names.get(int(i), str(int(i))): float(v[ids == i].mean() / 10.0)
                for i in np.unique(ids)}
        return out


UNITLESS = ("obj_corners_outside",)  # per-frame quantities that are not errors in mm

LABELS = {
    "hand_j_err_cm": "hand J err, mesh joints (cm)",
    "hand_j_err_posenet_cm": "hand J err, PoseNet (cm)",
    "hand_v_err_cm": "hand V err (cm)",
    "obj_v_err_cm": "object V err (cm)",
    "obj_chamfer_cm": "  object Chamfer, order-blind (cm)",
    "obj_corner_err_cm": "object corner err (cm)",
    "obj_corner_err_sym_cm": "  up to box half turns (cm)",
    "obj_corners_outside": "  GT corners outside the cube",
    "voxel_iou_hand": "voxel IoU, hand",
    "voxel_iou_obj": "voxel IoU, object",
}


def _fmt(v: float) -> str:
    return "n/a" if np.isnan(v) else f"{v:.3f}"


def json_safe(obj):
    """NaN metrics (e.g. hand errors on a split without hand ground truth) -> null: strict JSON."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and np.isnan(obj):
        return None
    return obj


def format_table(summary: dict[str, Any]) -> str:
    """A plain-text table of a summary (the printed report)."""
    rows = [(LABELS[k], _fmt(summary[k])) for k in LABELS if k in summary]
    per = summary.get("obj_v_err_cm_per_object", {})
    rows += [(f"  object V err, {name} (cm)", _fmt(v)) for name, v in sorted(per.items())]
    rows.append(("frames (with a hand mesh)", f"{summary['num_frames']} ({summary['num_frames_with_hand']})"))
    for key, label in (("frames_skipped", "frames skipped (not evaluated)"),
                       ("frames_with_few_points", "frames with < min_points in the crop")):
        if summary.get(key):
            rows.append((label, str(summary[key])))
    w = max(len(r[0]) for r in rows)
    return "\n".join(f"{a:<{w}}  {b:>10}" for a, b in rows)


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """split: source split name; max_batches: stop early (None = the whole split); batch_size;
    picture_rows: rows of the PNG grid; ho3d_submission: folder for pred.json / pred.zip or None;
    dexycb_results: path of a dex-ycb-toolkit HPE results file or None."""

    split: str = "val"
    batch_size: int = 8
    max_batches: int | None = None
    picture_rows: int = 4
    ho3d_submission: str | None = None
    dexycb_results: str | None = None

    def __post_init__(self):  # the command's flags, named as the user typed them
        if self.batch_size < 1:
            raise ValueError(f"--batch-size must be a positive integer, got {self.batch_size}")
        if self.max_batches is not None and self.max_batches < 1:
            raise ValueError(f"--max-batches must be a positive integer (leave it out for the whole "
                             f"split), got {self.max_batches}")
        if self.picture_rows < 0:
            raise ValueError(f"--picture-rows must be >= 0, got {self.picture_rows}")


def dexycb_image_joints(src, kept: dict) -> dict[int, np.ndarray]:
    """{toolkit image id: predicted joints (21,3) mm} for a DexYcbSource: its frame index is the
    toolkit's sample index when all 8 cameras are used and no hand is skipped; mirrored left
    hands are mirrored back (x -> -x) so the joints are in the real camera frame."""
    s = src.settings
    if s.left_hands == "skip" or len(src.serials) != 8:
        raise ValueError("--dexycb-results needs data with all 8 cameras and left_hands 'mirror' or 'keep' "
                         f"(got serials {tuple(s.serials)}, left_hands {s.left_hands!r}): otherwise the frame "
                         "index is not the toolkit's image id")
    out = {}
    for fid, (joints, _, _) in kept.items():
        left = src.sequences[int(src.mapping[fid][0])]["side"] == "left"
        out[fid] = joints * ([-1.0, 1.0, 1.0] if left and s.left_hands == "mirror" else 1.0)
    return out


def evaluate_batches(predict, variables, batches: Iterable[dict], pose_grid: int, shape_grid: int,
                     acc: Accumulator, picture_rows: int = 4, max_batches: int | None = None,
                     keep_predictions: bool = False):
    """Run predict over host batches -> (acc, picture samples, kept) where kept (keep_predictions)
    = {frame_id: (pred joints (21,3), pred hand verts (Vh,3), gt joints (21,3))}, camera-frame mm."""
    from sgf_jax.data.device import expand_batch

    jitted = jax.jit(predict)
    samples, kept = [], {}
    for i, host in enumerate(batches):
        if max_batches is not None and i >= max_batches:
            break
        dev = expand_batch({k: jnp.asarray(v) for k, v in host.items() if np.asarray(v).dtype.kind in "biuf"},
                           pose_grid, shape_grid)
        pred = jax.tree.map(np.asarray, jitted(variables, dev["vd_pose"], dev["vd_shape"]))
        batch = dict(host, vox=np.asarray(dev["vox"]))
        acc.add(batch, pred)
        meshes = "hand_verts" in pred  # else PoseNet only: its joints and corners
        if keep_predictions:
            joints = pred.get("hand_joints", pred.get("hand_joints_posenet"))
            jm = to_mm(joints, host["center"], host["cube"])
            vm = to_mm(pred["hand_verts"], host["center"], host["cube"]) if meshes else [None] * len(jm)
            gm = to_mm(host["joints"], host["center"], host["cube"])
            for j, fid in enumerate(np.asarray(host["frame_id"]).reshape(-1)):
                kept[int(fid)] = (jm[j], vm[j], gm[j])
        for j in range(len(host["center"])):
            if len(samples) >= picture_rows:
                break
            title = f"frame {int(host['frame_id'][j])}"
            if not meshes:
                s = {"hand_pred": pred["hand_joints_posenet"][j], "hand_gt": host["joints"][j],
                     "obj_pred": pred["obj_corners"][j], "obj_gt": host["corners"][j],
                     "title": title + ", PoseNet"}
            elif "obj_verts" in pred:
                s = {"hand_pred": pred["hand_verts"][j], "hand_gt": host["hand_verts"][j],
                     "obj_pred": pred["obj_verts"][j], "obj_gt": host["obj_verts"][j], "title": title}
            else:
                s = {"hand_pred": pred["hand_verts"][j], "hand_gt": host["hand_verts"][j],
                     "obj_pred": np.zeros((0, 3)), "obj_gt": host["obj_verts"][j], "title": title}
            samples.append({"vd": np.asarray(dev["vd_pose"][j, ..., 0]), **s})
    return acc, samples, kept


def check_meshes(assets: dict, src, where: str) -> None:
    """The checkpoint's model predicts meshes of the source's size (the metrics compare them
    vertex by vertex): a clear error otherwise, e.g. a MANO-hand model on the procedural-hand
    synthetic source, or data.sphere_level changed since training."""
    for part, key in (("hand", "hand_faces"), ("object", "obj_faces")):
        faces = getattr(src, key, None)
        if faces is None:
            continue
        ours, theirs = np.asarray(assets[key]), np.asarray(faces)
        sizes = [(int(f.max()) + 1, len(f)) for f in (ours, theirs)]
        if sizes[0] != sizes[1]:
            raise ValueError(
                f"the checkpoint's {part} mesh ({sizes[0][0]} vertices, {sizes[0][1]} faces) is "
                f"not the {part} mesh of {where} ({sizes[1][0]} vertices, {sizes[1][1]} faces): "
                f"evaluate on a source with the training run's {part} model"
                + (" and data.sphere_level" if part == "object" else ""))


def run(config, workdir: str, settings: EvalSettings = EvalSettings(), step: int | None = None) -> dict:
    """Restore WORKDIR's latest checkpoint (or `step`), evaluate `settings.split`, write
    WORKDIR/eval_<split>.json and eval_<split>.png (and the submission / results files asked
    for); returns the metrics dict, with 'not_written' {path: reason} for the files that could not
    be written (a full disk), if any."""
    from sgf_jax.data import pipeline, sources
    from sgf_jax.evaluate import ho3d, pictures
    from sgf_jax.training import task as task_lib

    # the model as trained: its meshes come from the checkpoint, not from today's source / cache
    config, variables, assets, model = task_lib.restore_model(workdir, step, config)
    stage = task_lib.trained_stage(variables)
    if stage == "pose":
        log.info("the checkpoint holds PoseNet only (a train.stages=pose run): its joints and "
                 "corners are evaluated")
        if settings.ho3d_submission:
            raise ValueError(f"--ho3d-submission needs hand meshes, and the checkpoint in {workdir} "
                             f"holds PoseNet only: train stage shape from it first "
                             f"(--config.train.stages=shape --config.train.init_from={workdir})")
    predict = make_predict(model, stage)
    src = sources.make_source(config.data.source, settings.split, **task_lib.source_kwargs(config, settings.split))
    check_meshes(assets, src, f"{config.data.source}:{settings.split}")
    # the dataset the frames come from (shards: the one they were prepared from)
    dataset = (str(src.meta.get("source", "")) if config.data.source == "shards"
               else config.data.source)
    # the files the official tools read are keyed by the dataset's own frame names / image ids,
    # which only the dataset's source knows: refused before the evaluation, not after it
    if settings.ho3d_submission and getattr(src, "items", None) is None:
        raise ValueError(f"--ho3d-submission needs the HO-3D source itself (its evaluation.txt "
                         f"frame names), got data.source={config.data.source!r}"
                         + (f" (shards of {dataset!r}): evaluate with --config.data.source="
                            f"{dataset or 'ho3d_v3'} --config.data.root=HO3D_ROOT"
                            if config.data.source == "shards" else ""))
    if settings.dexycb_results and getattr(src, "mapping", None) is None:
        raise ValueError(f"--dexycb-results needs the DexYCB source itself (the toolkit's image ids), "
                         f"got data.source={config.data.source!r}"
                         + (f" (shards of {dataset!r}): evaluate with --config.data.source=dexycb_s1 "
                            f"--config.data.root=DEXYCB_ROOT" if config.data.source == "shards" else ""))
    dcfg, tcfg = task_lib.data_configs(config, settings.split, settings.batch_size, train=False)
    dcfg = dataclasses.replace(dcfg, num_epochs=1, drop_remainder=False, shuffle=False)
    if settings.ho3d_submission and tcfg.on_empty != "keep":
        # the challenge scores every frame: one whose crop holds too few points is predicted from
        # the points there are (counted in 'frames_with_few_points') instead of being skipped
        log.info("--ho3d-submission: data.on_empty %r -> 'keep' (every frame gets a prediction)",
                 tcfg.on_empty)
        tcfg = dataclasses.replace(tcfg, on_empty="keep")
    names = getattr(src, "object_names", None)
    acc = Accumulator(dict(names) if names else None)
    it = pipeline.make_iterator(dcfg, tcfg, source=src)
    try:
        acc, samples, kept = evaluate_batches(predict, variables, it, config.data.pose_grid,
                                              config.data.shape_grid, acc,
                                              settings.picture_rows, settings.max_batches,
                                              keep_predictions=True)
    finally:
        it.close()
    summary = acc.summary()
    summary.update(split=settings.split, workdir=os.path.abspath(workdir),
                   frames_skipped=it.stats["skipped"],
                   frames_with_few_points=it.stats["few_point_frames"])
    if it.stats["few_point_frames"]:
        log.warning("%d frames had fewer than %d points in their crop and were predicted from the "
                    "points there were", it.stats["few_point_frames"], tcfg.min_points)
    # The outputs, each written whole or not at all (a full disk, a read-only folder): one that
    # cannot be written is listed in summary['not_written'] (path -> the OS's reason) and the
    # others are still written, so the evaluation's numbers are not lost with it.
    not_written: dict[str, str] = {}

    def output(path: str, write: Callable[[], Any]) -> bool:
        try:
            write()
            return True
        except OSError as err:
            not_written[os.path.abspath(path)] = err.strerror or str(err)
            return False

    if dataset.startswith("dexycb") and kept:
        from sgf_jax.evaluate import dexycb
        ids = sorted(kept)
        summary["dexycb_s1"] = dexycb.dexycb_scores(np.stack([kept[i][2] for i in ids]),
                                                     np.stack([kept[i][0] for i in ids]))
        if settings.dexycb_results:
            joints = dexycb_image_joints(src, kept)
            if output(settings.dexycb_results, lambda: dexycb.write_results(
                    settings.dexycb_results, ids, np.stack([joints[i] for i in ids]))):
                summary["dexycb_results"] = os.path.abspath(settings.dexycb_results)
    elif settings.dexycb_results:
        raise ValueError("--dexycb-results: no frame was predicted (an empty split?)")
    if settings.ho3d_submission:
        frame_names = [f"{seq}/{name}" for seq, name in src.items]
        preds = {frame_names[i]: ho3d.to_submission_frame(kept[i][0], kept[i][1]) for i in kept}
        paths = []
        if output(settings.ho3d_submission, lambda: paths.extend(
                ho3d.write_submission(settings.ho3d_submission, frame_names, preds))):
            summary["ho3d_submission"] = paths
    tag = settings.split.replace("/", "_")
    if samples:
        picture = os.path.join(workdir, f"eval_{tag}.png")
        output(picture, lambda: pictures.prediction_grid(picture, samples, settings.picture_rows))
    if not_written:
        summary["not_written"] = dict(not_written)
    table = os.path.join(workdir, f"eval_{tag}.json")
    output(table, lambda: write_text_atomic(table, json.dumps(json_safe(summary), indent=2)))
    if not_written:
        summary["not_written"] = not_written  # with the JSON's own, when it too was not written
    return summary
