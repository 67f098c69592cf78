"""Serialise an inference function + its variables into a self-contained artifact (see artifact.py).

`export_artifact(out_dir, infer_fn, variables, spec)` wraps `infer_fn(variables, vd_pose, vd_shape)`
(cube-frame outputs, docs/interfaces.md "models") into
`f(params_flat, {vd_pose, vd_shape, center, cube}) -> {name: array}` that takes uint8 occupancy
grids and returns every (B, N, 3) output in camera-frame millimetres (p * cube / 2 + center),
exports it with jax.export with a symbolic batch dimension for the requested platforms, and writes
manifest.json, function.jax, params.npz and a copy of the loader (sgf_artifact.py).
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import shutil
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax import export

from sgf_jax.inference import artifact
from sgf_jax.models import conv3d

FUNCTION_FILE, PARAMS_FILE, LOADER_FILE = "function.jax", "params.npz", "sgf_artifact.py"


@dataclasses.dataclass(frozen=True)
class ArtifactSpec:
    """What the artifact needs besides the function: grids, cube, faces, config, platforms."""

    pose_grid: int
    shape_grid: int
    cube_mm: float
    hand_faces: np.ndarray
    obj_faces: np.ndarray
    config: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    platforms: tuple[str, ...] = ("cpu", "cuda")
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # e.g. joint order, hand model


def flatten_variables(variables: Mapping) -> dict[str, np.ndarray]:
    """Nested dict of arrays -> {'params/PoseNet/conv/kernel': np.ndarray} ('/'-joined keys)."""
    out = {}

    def walk(prefix, node):
        if isinstance(node, Mapping):
            for k, v in node.items():
                if "/" in str(k):
                    raise ValueError(f"variable name {k!r} under {prefix!r} contains '/'")
                walk(f"{prefix}/{k}" if prefix else str(k), v)
        else:
            out[prefix] = np.asarray(node)

    walk("", variables)
    return out


def unflatten_variables(flat: Mapping[str, Any]) -> dict:
    """Inverse of flatten_variables."""
    out: dict = {}
    for key, value in flat.items():
        node = out
        *parents, leaf = key.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def camera_function(infer_fn: Callable) -> Callable:
    """infer_fn(variables, vd_pose (B,G,G,G,1) f32, vd_shape (B,g,g,g,1) f32) -> cube-frame dict
    ==> f(params_flat, inputs) -> outputs; (B, N, 3) outputs converted to camera-frame mm."""

    def f(params_flat, inputs):
        variables = unflatten_variables(params_flat)
        vd_pose = inputs["vd_pose"].astype(jnp.float32)[..., None]    # (B, G, G, G, 1)
        vd_shape = inputs["vd_shape"].astype(jnp.float32)[..., None]  # (B, g, g, g, 1)
        out = infer_fn(variables, vd_pose, vd_shape)
        half = (inputs["cube"] / 2.0)[:, None, None]   # (B, 1, 1)
        center = inputs["center"][:, None, :]          # (B, 1, 3)
        res = {}
        for name, x in out.items():
            x = jnp.asarray(x, jnp.float32)
            res[name] = x * half + center if x.ndim == 3 and x.shape[-1] == 3 else x
        return res

    return f


def input_specs(pose_grid: int, shape_grid: int, batch=None) -> dict[str, jax.ShapeDtypeStruct]:
    """ShapeDtypeStructs of the artifact's inputs; batch None = symbolic 'b'."""
    if batch is None:
        (batch,) = export.symbolic_shape("b")
    G, g = pose_grid, shape_grid
    return {"vd_pose": jax.ShapeDtypeStruct((batch, G, G, G), jnp.uint8),
            "vd_shape": jax.ShapeDtypeStruct((batch, g, g, g), jnp.uint8),
            "center": jax.ShapeDtypeStruct((batch, 3), jnp.float32),
            "cube": jax.ShapeDtypeStruct((batch,), jnp.float32)}


def _versions() -> dict[str, str]:
    import flax
    import sgf_jax
    import jaxlib
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "flax": flax.__version__,
            "numpy": np.__version__, "sgf_jax": sgf_jax.__version__, "python": platform.python_version()}


def _jsonable(x):
    """Config values -> JSON (tuples -> lists, numpy scalars -> Python)."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    return str(x)


def export_artifact(out_dir: str, infer_fn: Callable, variables: Mapping, spec: ArtifactSpec) -> dict:
    """Export and write the artifact; returns the manifest (also written to out_dir/manifest.json)."""
    flat = flatten_variables(variables)
    fn = camera_function(infer_fn)
    param_specs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in flat.items()}
    with conv3d.portable():  # pure XLA convolutions: the artifact can't carry the C++ CPU kernels
        exp = export.export(jax.jit(fn), platforms=tuple(spec.platforms))(
            param_specs, input_specs(spec.pose_grid, spec.shape_grid))
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, FUNCTION_FILE), "wb") as f:
        f.write(exp.serialize())
    np.savez(os.path.join(out_dir, PARAMS_FILE), **flat)
    shutil.copyfile(artifact.__file__, os.path.join(out_dir, LOADER_FILE))
    names_in = sorted(input_specs(spec.pose_grid, spec.shape_grid))
    n = len(flat)
    out_shapes = jax.eval_shape(fn, param_specs, input_specs(spec.pose_grid, spec.shape_grid))
    manifest = {
        "format": artifact.FORMAT_NAME,
        "format_version": artifact.FORMAT_VERSION,
        "config": _jsonable(spec.config),
        "pose_grid": int(spec.pose_grid), "shape_grid": int(spec.shape_grid), "cube_mm": float(spec.cube_mm),
        "inputs": {k: artifact._spec_of(a) for k, a in zip(names_in, exp.in_avals[n:])},
        "outputs": {k: artifact._spec_of(a) for k, a in zip(sorted(out_shapes), exp.out_avals)},
        "output_units": {k: ("mm, camera frame (OpenCV)" if len(a.shape) == 3 and a.shape[-1] == 3 else "as the model")
                         for k, a in out_shapes.items()},
        "platforms": list(exp.platforms),
        "params": {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in flat.items()},
        "hand_faces": np.asarray(spec.hand_faces, np.int32).tolist(),
        "obj_faces": np.asarray(spec.obj_faces, np.int32).tolist(),
        "versions": _versions(),
        "extra": _jsonable(spec.extra),
        "files": {key: {"path": name, "sha256": artifact.sha256(os.path.join(out_dir, name))}
                  for key, name in (("function", FUNCTION_FILE), ("params", PARAMS_FILE), ("loader", LOADER_FILE))},
    }
    with open(os.path.join(out_dir, artifact.MANIFEST), "w") as f:
        json.dump(manifest, f)
    return manifest
