"""Serialise an inference function + its variables into a self-contained artifact (see artifact.py).

`export_artifact(out_dir, infer_fn, variables, spec)` wraps `infer_fn(variables, vd_pose, vd_shape)`
(cube-frame outputs, docs/interfaces.md "models") into
`f(params_flat, {vd_pose, vd_shape, center, cube}) -> {name: array}` that takes uint8 occupancy
grids and returns every (B, N, 3) output in camera-frame millimetres (p * cube / 2 + center),
exports it with jax.export with a symbolic batch dimension for the requested platforms, and writes
manifest.json, function.jax, params.npz and a copy of the loader (sgf_artifact.py); on CPU also the
program that calls the C++ kernels, their source and builder (function_cpu_kernels.jax,
cpu_kernels.cc, sgf_artifact_kernels.py), which the loader uses where it can build them.
"""
from __future__ import annotations

import contextlib
import dataclasses
import glob
import json
import os
import platform
import re
import shutil
import tempfile
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax import export

from sgf_jax.inference import artifact
from sgf_jax.models import conv3d

FUNCTION_FILE, PARAMS_FILE, LOADER_FILE = "function.jax", "params.npz", "sgf_artifact.py"
STAGE_PREFIX = ".export-"  # the folder in out_dir that an export writes before moving its files in


class ArtifactWriteError(RuntimeError):
    """The artifact's files could not be written in out_dir (a full disk, a quota, a read-only
    folder); the message names the folder, the OS's reason and the room the artifact needs.
    out_dir is left as it was, an earlier artifact there included."""


PLATFORMS = ("cpu", "cuda", "rocm", "tpu")  # what jax.export lowers for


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

    def __post_init__(self):
        unknown = [p for p in self.platforms if p not in PLATFORMS]
        if unknown or not self.platforms:
            # jax.export lowers for a misspelt name too: an artifact that no machine would run
            raise ValueError(f"platforms {list(self.platforms)}: expected some of {list(PLATFORMS)}"
                             + (f"; unknown: {unknown}" if unknown else ""))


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


def _export_cpu_kernels(fn: Callable, param_specs, specs) -> tuple[export.Exported, list[str]] | None:
    """fn exported for CPU alone as traced here, with the C++ kernels, and the FFI targets it calls;
    None where they are unavailable (no compiler, several devices) or the function calls none."""
    from sgf_jax.models import cpu_kernels
    if not cpu_kernels.usable(jnp.float32):
        return None
    def with_kernels(params, inputs):  # a function of its own: jit's trace cache ignores portable()
        return fn(params, inputs)

    exp = export.export(jax.jit(with_kernels), platforms=("cpu",),
                        disabled_checks=[export.DisabledSafetyCheck.custom_call(t) for t in cpu_kernels.TARGETS])(
        param_specs, specs)
    text = exp.mlir_module()
    used = sorted(t for t in cpu_kernels.TARGETS if re.search(rf"custom_call @{t}\b", text))
    return (exp, used) if used else None


def export_artifact(out_dir: str, infer_fn: Callable, variables: Mapping, spec: ArtifactSpec,
                    cpu_kernels: bool = True) -> dict:
    """Export and write the artifact; returns the manifest (also written to out_dir/manifest.json).

    function.jax is the portable program (pure XLA, for every platform in spec.platforms). With
    cpu_kernels (and 'cpu' among the platforms, and the kernels built here), the artifact also
    carries the CPU program as traced in-process, calling sgf_jax's C++ kernels, with their source
    and its builder: the loader builds them (a C++ compiler is all it needs) and runs that program
    on CPU, or falls back to the portable one, saying why (artifact.py).

    The files are written into a folder inside out_dir and then moved into place (_swap_in), so
    re-exporting over an artifact, or a killed export, never leaves a mix of two exports."""
    # the folder first: one that cannot be written is refused before the tracing and lowering
    made = not os.path.isdir(out_dir)  # removed again if the export fails
    try:
        os.makedirs(out_dir, exist_ok=True)
        for left in glob.glob(os.path.join(out_dir, STAGE_PREFIX + "*")):  # a killed export's
            shutil.rmtree(left, ignore_errors=True)
        stage = tempfile.mkdtemp(prefix=STAGE_PREFIX, dir=out_dir)  # same filesystem: renames, not copies
    except OSError as err:
        if made:
            with contextlib.suppress(OSError):
                os.rmdir(out_dir)
        raise ArtifactWriteError(f"the artifact cannot be written in {out_dir}: {err.strerror or err}"
                                 + (f" ({err.filename})" if err.filename not in (None, out_dir) else "")) from err
    try:
        flat = flatten_variables(variables)
        fn = camera_function(infer_fn)
        param_specs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in flat.items()}
        specs = input_specs(spec.pose_grid, spec.shape_grid)
        with conv3d.portable():  # pure XLA convolutions: runs wherever jax does
            exp = export.export(jax.jit(fn), platforms=tuple(spec.platforms))(param_specs, specs)
        fast = _export_cpu_kernels(fn, param_specs, specs) if cpu_kernels and "cpu" in spec.platforms else None
        try:
            manifest = _write_files(stage, exp, fast, flat, spec, fn, param_specs)
        except OSError as err:  # nothing in out_dir has been touched yet
            raise _write_failed(out_dir, err, exp, fast, flat) from err
        _swap_in(stage, out_dir, [f["path"] for f in manifest["files"].values()])  # renames only
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        if made:
            with contextlib.suppress(OSError):
                os.rmdir(out_dir)  # the folder this export made, if nothing else came into it
        raise
    shutil.rmtree(stage, ignore_errors=True)
    return manifest


def _write_failed(out_dir: str, err: OSError, exp, fast, flat) -> ArtifactWriteError:
    """The error of an export whose files could not be written: the folder, the file, the OS's
    reason and about how much room the artifact takes (its programs and parameters)."""
    size = len(exp.serialize()) + sum(np.asarray(v).nbytes for v in flat.values())
    if fast is not None:
        size += len(fast[0].serialize())
    room = f"{size / 2**20:.1f} MiB" if size >= 2**20 else f"{max(size // 1024, 1)} KiB"
    where = f" ({os.path.basename(err.filename)})" if err.filename else ""
    return ArtifactWriteError(
        f"the artifact could not be written in {out_dir}: {err.strerror or err}{where}; it takes "
        f"about {room}. Nothing in {out_dir} was changed (an artifact there before is as it "
        f"was): free space there or export to another --out")


def _write_files(stage: str, exp, fast, flat, spec: ArtifactSpec, fn, param_specs) -> dict:
    """Write every file of the artifact, the manifest last, into the empty folder ``stage``."""
    from sgf_jax.models import cpu_kernels as kernels_lib, ffi_build

    with _named(FUNCTION_FILE), open(os.path.join(stage, FUNCTION_FILE), "wb") as f:
        f.write(exp.serialize())
    with _named(PARAMS_FILE):
        np.savez(os.path.join(stage, PARAMS_FILE), **flat)
    with _named(LOADER_FILE):
        shutil.copyfile(artifact.__file__, os.path.join(stage, LOADER_FILE))
    files = [("function", FUNCTION_FILE), ("params", PARAMS_FILE), ("loader", LOADER_FILE)]
    kernels = None
    if fast is not None:
        fast_exp, used = fast
        with _named(artifact.CPU_FUNCTION_FILE), open(os.path.join(stage, artifact.CPU_FUNCTION_FILE), "wb") as f:
            f.write(fast_exp.serialize())
        for src, name in ((kernels_lib.SOURCE, artifact.CPU_KERNELS_SOURCE),
                          (ffi_build.__file__, artifact.CPU_KERNELS_BUILDER)):
            with _named(name):
                shutil.copyfile(src, os.path.join(stage, name))
        files += [("cpu_function", artifact.CPU_FUNCTION_FILE), ("cpu_kernels_source", artifact.CPU_KERNELS_SOURCE),
                  ("cpu_kernels_builder", artifact.CPU_KERNELS_BUILDER)]
        kernels = {"vector_width": kernels_lib.load().vector_width,
                   "targets": {t: kernels_lib.TARGETS[t] for t in used},
                   "build_parts": kernels_lib.BUILD_PARTS}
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
        "files": {key: {"path": name, "sha256": artifact.sha256(os.path.join(stage, name))}
                  for key, name in files},
    }
    if kernels is not None:
        manifest["cpu_kernels"] = kernels
    with _named(artifact.MANIFEST), open(os.path.join(stage, artifact.MANIFEST), "w") as f:
        json.dump(manifest, f)
    for name in [f["path"] for f in manifest["files"].values()] + [artifact.MANIFEST]:
        _fsync(os.path.join(stage, name))
    return manifest


@contextlib.contextmanager
def _named(name: str):
    """An OSError while writing the artifact's file ``name`` names it (a failed write() names
    none; a failed copy names the source or none)."""
    try:
        yield
    except OSError as err:
        raise OSError(err.errno, err.strerror, name) from err


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _swap_in(stage: str, out_dir: str, names: list[str]) -> None:
    """Move the staged artifact into out_dir. The old manifest goes first and the new one comes
    last, each in one rename, so a process killed at any point leaves out_dir holding the old
    artifact whole, the new one whole, or no manifest (which the loader reports as no artifact),
    never a manifest whose files belong to another export. Files the old manifest listed and the
    new one does not (e.g. the CPU-kernel program) are removed; any other file in out_dir is kept."""
    old_manifest = os.path.join(out_dir, artifact.MANIFEST)
    stale: list[str] = []
    try:
        with open(old_manifest) as f:
            stale = [e["path"] for e in json.load(f)["files"].values() if isinstance(e.get("path"), str)]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        pass  # no previous artifact here, or not one this exporter wrote
    if os.path.lexists(old_manifest):
        os.remove(old_manifest)
    for name in names:
        os.replace(os.path.join(stage, name), os.path.join(out_dir, name))
    for name in set(stale) - set(names):
        p = os.path.join(out_dir, os.path.basename(name))
        if os.path.isfile(p):
            os.remove(p)
    os.replace(os.path.join(stage, artifact.MANIFEST), old_manifest)
