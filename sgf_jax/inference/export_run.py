"""Export a trained workdir: restore -> HandObjectNet.infer -> artifact (see exporter / artifact).

`run(config, workdir, out_dir, ...) -> metrics` is what `python -m sgf_jax.export` calls; it has
the shape of sgf_jax.evaluate.runner.run (STYLE 12). The metrics describe the artifact and, with
verify_batch > 0, the largest difference between the loaded artifact and the in-process model on
a batch of the validation split (mm).

The model is rebuilt from the checkpoint alone (its config and the model assets saved with it:
template meshes, faces, joint regressor), so exporting needs no dataset on the machine; only
verify_batch > 0 opens the validation split. Checkpoints written before assets were saved fall
back to opening the configured data source for the meshes.
"""
from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np

from sgf_jax.inference import artifact, exporter


def artifact_spec(config, hand_faces, obj_faces, platforms=("cpu", "cuda")) -> exporter.ArtifactSpec:
    from sgf_jax.hands.joints import CANONICAL_NAMES
    return exporter.ArtifactSpec(
        pose_grid=int(config.data.pose_grid), shape_grid=int(config.data.shape_grid),
        cube_mm=float(config.data.cube_mm), hand_faces=np.asarray(hand_faces),
        obj_faces=np.asarray(obj_faces), config=config.to_dict(), platforms=tuple(platforms),
        extra={"joint_order": list(CANONICAL_NAMES), "hand_model": config.data.hand_model,
               "source": config.data.source})


def run(config, workdir: str, out_dir: str, step: int | None = None, platforms=("cpu", "cuda"),
        verify_batch: int = 0, cpu_kernels: bool = True) -> dict[str, Any]:
    """Restore WORKDIR's latest checkpoint (or `step`) and write the artifact to out_dir
    (cpu_kernels: exporter.export_artifact's)."""
    from sgf_jax.models.pipeline import make_infer
    from sgf_jax.training import task as task_lib

    config, variables, assets, model = task_lib.restore_model(workdir, step, config)
    if task_lib.trained_stage(variables) == "pose":
        raise ValueError(f"the checkpoint in {workdir} holds PoseNet only (a train.stages=pose "
                         f"run) and an artifact predicts meshes: train stage shape from it first "
                         f"(--config.train.stages=shape --config.train.init_from={workdir})")
    manifest = exporter.export_artifact(
        out_dir, make_infer(model), variables,
        artifact_spec(config, assets["hand_faces"], assets["obj_faces"], platforms), cpu_kernels=cpu_kernels)
    result: dict[str, Any] = {
        "out_dir": os.path.abspath(out_dir), "platforms": manifest["platforms"],
        "cpu_kernels": sorted(manifest.get("cpu_kernels", {}).get("targets", [])),
        "num_params": int(sum(int(np.prod(p["shape"])) for p in manifest["params"].values())),
        "outputs": {k: v["shape"] for k, v in manifest["outputs"].items()},
        "bytes": {f["path"]: os.path.getsize(os.path.join(out_dir, f["path"])) for f in manifest["files"].values()},
    }
    if verify_batch > 0:
        result["max_abs_diff_mm"] = verify(task_lib.build_task(config), variables, out_dir,
                                           verify_batch, model)
    return result


def verify(task, variables, out_dir: str, batch: int, model=None) -> float:
    """Largest |artifact - in-process| (mm) on `batch` validation examples (in-process: ``model``,
    default the task's)."""
    import jax.numpy as jnp
    from sgf_jax.data.device import expand_batch
    from sgf_jax.geometry import voxels
    from sgf_jax.models.pipeline import make_infer

    it = task.val_iterator(batch, 0, 1)
    host = next(it)
    it.close()
    dev = expand_batch({k: jnp.asarray(v) for k, v in host.items() if np.asarray(v).dtype.kind in "biuf"},
                       task.pose_grid, task.shape_grid)
    want = jax.jit(exporter.camera_function(make_infer(model if model is not None else task.model)))(
        exporter.flatten_variables(variables),
        {"vd_pose": dev["vd_pose"][..., 0].astype(jnp.uint8), "vd_shape": dev["vd_shape"][..., 0].astype(jnp.uint8),
         "center": jnp.asarray(host["center"]), "cube": jnp.asarray(host["cube"])})
    art = artifact.load(out_dir)
    got = art(voxels.unpack_bits(host["vd_pose"], task.pose_grid), voxels.unpack_bits(host["vd_shape"], task.shape_grid),
              host["center"], host["cube"])
    return float(max(np.abs(np.asarray(want[k]) - got[k]).max() for k in got))
