"""Load an exported sgf_jax inference artifact with jax and numpy only.

This file imports nothing from sgf_jax (export copies it into the artifact as `sgf_artifact.py`,
so `import sgf_artifact; sgf_artifact.load(DIR)` works without sgf_jax installed).

An artifact directory holds:
- manifest.json: format name and version, the training config, grid and cube sizes, input and
  output names / shapes ('b' = the symbolic batch) / dtypes, the parameter spec, template faces,
  library versions, and the sha256 of each file;
- function.jax: `jax.export` serialisation of f(params, inputs) -> outputs, symbolic batch,
  lowered for the platforms listed in the manifest (e.g. cpu and cuda);
- params.npz: the flattened variables ('/'-joined paths), passed to the function as a dict;
- optionally (exported on CPU with sgf_jax's C++ kernels; manifest 'cpu_kernels'):
  function_cpu_kernels.jax, the CPU program as sgf_jax runs it, calling those kernels through the
  XLA FFI, with their source (cpu_kernels.cc) and builder (sgf_artifact_kernels.py). On CPU the
  loader builds the kernels with the system C++ compiler (once per machine, cached under
  $SGF_ARTIFACT_CACHE, default ~/.cache/sgf_artifact), registers them and runs that program; where
  it can't (no compiler, a failed build) it warns, saying why, and runs function.jax, which
  computes the same outputs. `Artifact.cpu_kernels` says which ran; SGF_ARTIFACT_CPU_KERNELS=0 or
  load(..., cpu_kernels=False) asks for the portable program.

Inputs (per manifest): vd_pose (b, G, G, G) uint8 occupancy at the PoseNet grid, vd_shape
(b, g, g, g) uint8 at the VoxelNet grid, center (b, 3) float32 mm, cube (b,) float32 mm.
Outputs: float32 camera-frame mm (OpenCV) meshes, joints and corners; see manifest['outputs'].
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import sys
import warnings
from typing import Any

import numpy as np

FORMAT_NAME = "sgf_jax-inference"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
REQUIRED_FIELDS = ("format", "format_version", "config", "pose_grid", "shape_grid", "cube_mm",
                   "inputs", "outputs", "platforms", "params", "hand_faces", "obj_faces",
                   "versions", "files")
REQUIRED_FILES = ("function", "params")
CPU_FUNCTION_FILE, CPU_KERNELS_SOURCE, CPU_KERNELS_BUILDER = (
    "function_cpu_kernels.jax", "cpu_kernels.cc", "sgf_artifact_kernels.py")
CPU_KERNELS_ENV, CACHE_ENV = "SGF_ARTIFACT_CPU_KERNELS", "SGF_ARTIFACT_CACHE"


class ArtifactError(ValueError):
    """An artifact directory that cannot be loaded (the message says which file / field and why)."""


def sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(directory: str) -> dict[str, Any]:
    """manifest.json -> dict, checked: format name and version, required fields, grid consistency."""
    path = os.path.join(directory, MANIFEST)
    if not os.path.isfile(path):
        raise ArtifactError(f"{directory}: no {MANIFEST}; not an sgf_jax inference artifact (or an "
                            "export stopped before it finished: export again)")
    try:
        with open(path) as f:
            m = json.load(f)
    except json.JSONDecodeError as e:
        raise ArtifactError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT_NAME:
        raise ArtifactError(f"{path}: format is {m.get('format') if isinstance(m, dict) else None!r}, "
                            f"expected {FORMAT_NAME!r}")
    if m.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(f"{path}: artifact format version {m.get('format_version')!r}, this loader "
                            f"reads version {FORMAT_VERSION}; re-export the model with this sgf_jax "
                            f"(python -m sgf_jax.export) or load it with the matching release")
    missing = [k for k in REQUIRED_FIELDS if k not in m]
    if missing:
        raise ArtifactError(f"{path}: incomplete manifest, missing fields {missing}")
    missing = [k for k in REQUIRED_FILES if k not in m["files"]]
    if missing:
        raise ArtifactError(f"{path}: manifest 'files' lacks entries {missing}")
    G, g = m["pose_grid"], m["shape_grid"]
    want = {"vd_pose": ["b", G, G, G], "vd_shape": ["b", g, g, g], "center": ["b", 3], "cube": ["b"]}
    for name, shape in want.items():
        got = m["inputs"].get(name, {}).get("shape")
        if got != shape:
            raise ArtifactError(f"{path}: input {name!r} has shape {got}, but the manifest's grids "
                                f"(pose_grid {G}, shape_grid {g}) need {shape}")
    return m


def _spec_of(aval) -> dict[str, Any]:
    return {"shape": [d if isinstance(d, int) else str(d) for d in aval.shape], "dtype": str(aval.dtype)}


class Artifact:
    """A loaded artifact: `artifact(vd_pose, vd_shape, center, cube) -> dict of numpy arrays`.

    Attributes: manifest (dict), params (dict name -> np.ndarray), exported (jax.export.Exported:
    the program that runs), cpu_kernels ('on', or why the portable program runs), hand_faces (F, 3)
    int32, obj_faces (F', 3) int32, pose_grid, shape_grid, cube_mm.
    """

    def __init__(self, directory: str, check_hashes: bool = True, cpu_kernels: bool | None = None):
        import jax  # imported here so reading a manifest needs numpy only
        from jax import export

        self.directory = directory
        self.manifest = m = read_manifest(directory)
        paths = {}
        for key, entry in m["files"].items():
            p = os.path.join(directory, entry["path"])
            if not os.path.isfile(p):
                raise ArtifactError(f"{directory}: manifest lists {key} file {entry['path']!r}, which is missing")
            if check_hashes and sha256(p) != entry.get("sha256"):
                raise ArtifactError(f"{p}: sha256 differs from the manifest's; the file does not belong "
                                    f"to this manifest (mixed or modified artifact)")
            paths[key] = p
        with np.load(paths["params"]) as z:
            self.params = {k: z[k] for k in z.files}
        spec = {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in self.params.items()}
        if spec != m["params"]:
            bad = sorted(set(spec) ^ set(m["params"])) or sorted(
                k for k in spec if spec[k] != m["params"][k])
            raise ArtifactError(f"{paths['params']}: parameters do not match manifest 'params' (e.g. {bad[:3]})")
        with open(paths["function"], "rb") as f:
            try:
                self.exported = export.deserialize(bytearray(f.read()))
            except Exception as e:  # a corrupt file or a jax too old to read it
                raise ArtifactError(f"{paths['function']}: cannot deserialise with jax "
                                    f"{jax.__version__} ({type(e).__name__}: {e})") from None
        n_params = len(self.params)
        in_avals = self.exported.in_avals[n_params:]
        names = sorted(m["inputs"])  # a dict argument flattens in sorted key order
        got_in = {n: _spec_of(a) for n, a in zip(names, in_avals)}
        if len(in_avals) != len(names) or got_in != m["inputs"]:
            raise ArtifactError(f"{paths['function']}: the function's inputs {got_in} do not match the "
                                f"manifest's {m['inputs']}")
        got_out = {n: _spec_of(a) for n, a in zip(sorted(m["outputs"]), self.exported.out_avals)}
        if got_out != m["outputs"]:
            raise ArtifactError(f"{paths['function']}: the function's outputs {got_out} do not match the "
                                f"manifest's {m['outputs']}")
        backend = jax.default_backend()
        platform = "cuda" if backend == "gpu" else backend
        if platform not in self.exported.platforms:
            raise ArtifactError(f"{directory}: exported for {list(self.exported.platforms)}, but jax runs on "
                                f"{platform}; re-export with that platform")
        self.cpu_kernels = "not on CPU" if platform != "cpu" else "not in this artifact"
        if platform == "cpu" and "cpu_kernels" in m:
            if cpu_kernels is None:
                cpu_kernels = os.environ.get(CPU_KERNELS_ENV, "1") != "0"
            if not cpu_kernels:
                self.cpu_kernels = f"off (asked for the portable program: {CPU_KERNELS_ENV}=0 or cpu_kernels=False)"
            else:
                try:
                    self.exported, self.cpu_kernels = _with_cpu_kernels(m, paths, self.exported), "on"
                except _KernelsUnavailable as e:
                    self.cpu_kernels = f"unavailable: {e}"
                    warnings.warn(f"{directory}: running the portable program on CPU, slower than with "
                                  f"sgf_jax's C++ kernels, which are unavailable ({CPU_KERNELS_ENV}=0 "
                                  f"silences this): {e}", RuntimeWarning, stacklevel=3)
        self._jax = jax
        self._call = jax.jit(self.exported.call)  # compiled once per batch size
        self._device_params = None
        self.pose_grid, self.shape_grid = int(m["pose_grid"]), int(m["shape_grid"])
        self.cube_mm = float(m["cube_mm"])
        self.hand_faces = np.asarray(m["hand_faces"], np.int32).reshape(-1, 3)
        self.obj_faces = np.asarray(m["obj_faces"], np.int32).reshape(-1, 3)

    def __call__(self, vd_pose, vd_shape, center, cube=None) -> dict[str, np.ndarray]:
        """Run the exported function on a batch; cube defaults to the manifest's cube_mm."""
        center = np.asarray(center, np.float32).reshape(-1, 3)
        b = len(center)
        cube = np.full((b,), self.cube_mm, np.float32) if cube is None else np.asarray(cube, np.float32).reshape(b)
        inputs = {"vd_pose": np.asarray(vd_pose, np.uint8), "vd_shape": np.asarray(vd_shape, np.uint8),
                  "center": center, "cube": cube}
        for name, x in inputs.items():
            want = [b] + self.manifest["inputs"][name]["shape"][1:]
            if list(x.shape) != want:
                raise ArtifactError(f"input {name}: expected shape {want}, got {list(x.shape)}")
        if self._device_params is None:
            self._device_params = self._jax.device_put(self.params)
        out = self._call(self._device_params, inputs)
        return {k: np.asarray(v) for k, v in out.items()}


class _KernelsUnavailable(RuntimeError):
    pass


_REGISTERED: dict[str, str] = {}  # FFI target -> the library this loader registered it from


def cache_dir() -> str:
    """Where the loader keeps the kernels it builds: $SGF_ARTIFACT_CACHE, else ~/.cache/sgf_artifact."""
    return os.environ.get(CACHE_ENV) or os.path.join(os.path.expanduser("~"), ".cache", "sgf_artifact")


def _with_cpu_kernels(m: dict, paths: dict, portable):
    """The artifact's CPU program with its kernels built and registered (or already registered by
    sgf_jax in this process from the same source); raises _KernelsUnavailable saying why not."""
    from jax import export

    k = m["cpu_kernels"]
    need = ("cpu_function", "cpu_kernels_source", "cpu_kernels_builder")
    if not all(key in paths for key in need):
        raise ArtifactError(f"manifest 'cpu_kernels' without the files {[key for key in need if key not in paths]}")
    width, targets = int(k["vector_width"]), dict(k["targets"])
    # sgf_jax's own kernels, where this process has sgf_jax, register under the same target names,
    # and XLA refuses a second library's handler for a name: so let sgf_jax register them, and use
    # them if they are built from the same source for a width that divides the artifact's
    own = sys.modules.get("sgf_jax.models.cpu_kernels")
    loaded = own.load() if own is not None else None
    if loaded is not None:
        if sha256(str(own.SOURCE)) != m["files"]["cpu_kernels_source"]["sha256"] or width % loaded.vector_width:
            raise _KernelsUnavailable("this process already runs sgf_jax's kernels, built from another source "
                                      "or vector width; load the artifact in a process of its own")
    else:
        spec = importlib.util.spec_from_file_location("sgf_artifact_kernels", paths["cpu_kernels_builder"])
        builder = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(builder)
        try:
            # the source's parts compiled at once, one per core (artifacts since session 33)
            parts = {"parts": min(int(k["build_parts"]), builder.usable_cpus())} if "build_parts" in k else {}
            lib = str(builder.build(paths["cpu_kernels_source"], cache_dir(), {"SGF_JAX_VECTOR_WIDTH": width},
                                    **parts))
        except (builder.BuildError, OSError) as e:
            raise _KernelsUnavailable(str(e)) from None
        # the same refusal (it would fail every later compile): one set of kernels per process
        other = sorted({p for t, p in _REGISTERED.items() if t in targets and p != lib})
        if other:
            raise _KernelsUnavailable(f"this process already runs other kernels under these names ({other[0]}); "
                                      f"load the artifact in a process of its own")
        try:
            builder.register(lib, {t: s for t, s in targets.items() if t not in _REGISTERED})
        except (OSError, AttributeError) as e:
            raise _KernelsUnavailable(f"{lib}: {e}") from None
        _REGISTERED.update(dict.fromkeys(targets, lib))
    with open(paths["cpu_function"], "rb") as f:
        try:
            fast = export.deserialize(bytearray(f.read()))
        except Exception as e:
            raise ArtifactError(f"{paths['cpu_function']}: cannot deserialise ({type(e).__name__}: {e})") from None
    specs = lambda e: [_spec_of(a) for a in (*e.in_avals, *e.out_avals)]  # noqa: E731 (symbolic dims by name)
    if specs(fast) != specs(portable):
        raise ArtifactError(f"{paths['cpu_function']}: its inputs / outputs differ from {paths['function']}'s")
    return fast


def load(directory: str, check_hashes: bool = True, cpu_kernels: bool | None = None) -> Artifact:
    """Load and check an artifact directory (raises ArtifactError with the reason). cpu_kernels:
    run the artifact's CPU-kernel program where it has one (default: unless
    $SGF_ARTIFACT_CPU_KERNELS is 0)."""
    return Artifact(directory, check_hashes, cpu_kernels)
