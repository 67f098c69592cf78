"""YCB object models -> sphere approximations (SPEC 5), cached on disk by object name.

Models: MODELS_DIR/OBJNAME/textured_simple.obj (metres, as released with YCB-Video, HO-3D and
DexYCB). Each mesh is converted to mm and registered once with
`sgf_jax.objects.approximation.register` (a level-4 icosphere deformed to it); the result is kept
in CACHE_DIR/ycb_<name>_<key>.npz, where the key hashes the mesh file and the settings, so a changed
mesh or setting re-registers. Object ids follow the DexYCB toolkit's class ids (1..21).
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import os
import tempfile

import numpy as np

from sgf_jax.io.files import DataFileError

YCB_CLASSES = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
    5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
    9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
    13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors",
    18: "040_large_marker", 19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}
YCB_IDS = {name: i for i, name in YCB_CLASSES.items()}
CACHE_ENV_VAR = "SGF_JAX_CACHE"


def default_cache_dir() -> str:
    """$SGF_JAX_CACHE/ycb, else ~/.cache/sgf_jax/ycb."""
    base = os.environ.get(CACHE_ENV_VAR) or os.path.join(os.path.expanduser("~"), ".cache", "sgf_jax")
    return os.path.join(base, "ycb")


def object_id(name: str) -> int:
    """DexYCB class id (1..21) of a YCB object name; unknown name -> ValueError listing the known."""
    if name not in YCB_IDS:
        raise ValueError(f"unknown YCB object name {name!r}; known: {sorted(YCB_IDS)}")
    return YCB_IDS[name]


@dataclasses.dataclass(frozen=True)
class YcbSettings:
    """models_dir: folder of OBJNAME/textured_simple.obj; cache_dir: None -> default_cache_dir();
    level / iters: registration settings (paper: 4 / 2000); mesh_file: the file name per object."""
    models_dir: str
    cache_dir: str | None = None
    level: int = 4
    iters: int = 2000
    mesh_file: str = "textured_simple.obj"


class YcbObjects:
    """Per-object mesh, rest corners and sphere approximation (mm, object frame), cached."""

    def __init__(self, settings: YcbSettings):
        self.settings = settings
        if not os.path.isdir(settings.models_dir):
            raise FileNotFoundError(
                f"YCB models folder {settings.models_dir} not found (expected "
                f"MODELS/OBJNAME/{settings.mesh_file}; HO-3D: ROOT/../YCB_Video_Models/models, "
                "DexYCB: ROOT/models; or set data.models_dir)")
        self.cache_dir = settings.cache_dir or default_cache_dir()
        self._approx: dict[str, np.ndarray] = {}
        self._corners: dict[str, np.ndarray] = {}

    def mesh_path(self, name: str) -> str:
        object_id(name)
        path = os.path.join(self.settings.models_dir, name, self.settings.mesh_file)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"YCB model for {name!r} not found at {path}")
        return path

    def load_mesh(self, name: str):
        """-> verts (V, 3) float64 mm, faces (F, 3) int64 of the object's model."""
        import trimesh
        path = self.mesh_path(name)
        try:
            mesh = trimesh.load(path, force="mesh", process=False, skip_materials=True)
        except Exception as e:  # trimesh raises many types on bad files
            raise DataFileError(f"{path}: cannot read the mesh ({type(e).__name__}: {e})") from e
        verts, faces = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
        if len(verts) == 0 or len(faces) == 0:
            raise DataFileError(f"{path}: mesh has {len(verts)} vertices and {len(faces)} faces")
        return verts * 1000.0, faces

    def corners_rest(self, name: str) -> np.ndarray:
        """(8, 3) float32 mm corners of the model's axis-aligned box, x-major (x, y, z in {-, +})."""
        if name not in self._corners:
            v, _ = self.load_mesh(name)
            lo, hi = v.min(0), v.max(0)
            self._corners[name] = np.array(
                [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]]
                 for i, j, k in itertools.product((0, 1), repeat=3)], np.float32)
        return self._corners[name]

    def _cache_path(self, name: str) -> str:
        h = hashlib.sha1()
        with open(self.mesh_path(name), "rb") as f:
            h.update(f.read())
        h.update(f"level={self.settings.level};iters={self.settings.iters}".encode())
        return os.path.join(self.cache_dir, f"ycb_{name}_{h.hexdigest()[:16]}.npz")

    def _read_cached(self, names) -> list[str]:
        """Load the cached approximations of ``names``; -> the names not cached."""
        todo = []
        for n in sorted(set(names) - set(self._approx)):
            path = self._cache_path(n)
            if os.path.isfile(path):
                with np.load(path) as z:
                    verts = z["verts"].astype(np.float32)
                if verts.shape == (10 * 4 ** self.settings.level + 2, 3):  # icosphere vertex count
                    self._approx[n] = verts
                    continue
            todo.append(n)
        return todo

    def prepare(self, names) -> None:
        """Register every name not yet cached, all in one batch, and write the cache files; other
        processes that need them meanwhile (the ranks of a node) wait and read them."""
        if not self._read_cached(names):
            return
        from sgf_jax.io.files import cache_lock
        from sgf_jax.objects.approximation import register
        os.makedirs(self.cache_dir, exist_ok=True)
        with cache_lock(os.path.join(self.cache_dir, ".register.lock"),
                        f"registering YCB objects {sorted(names)}"):
            todo = self._read_cached(names)
            if not todo:
                return
            meshes = [self.load_mesh(n) for n in todo]
            fits = register(meshes, level=self.settings.level, iters=self.settings.iters, names=todo)
            for n, fit in zip(todo, fits):
                self.store(n, fit.verts, chamfer_mm=fit.chamfer_mm, p95_mm=fit.p95_mm)

    def store(self, name: str, verts, **quality) -> str:
        """Cache `verts` (V, 3) mm as `name`'s approximation (as `prepare` does) -> the cache path.

        Also the way to reuse registrations made elsewhere (python -m sgf_jax.objects.register).
        """
        verts = np.asarray(verts, np.float32)
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise ValueError(f"YCB approximation of {name!r}: expected (V, 3), got {verts.shape}")
        path = self._cache_path(name)
        os.makedirs(self.cache_dir, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.cache_dir, suffix=".npz")
        os.close(fd)
        np.savez(tmp, verts=verts, **{k: np.float32(v) for k, v in quality.items()})
        os.replace(tmp, path)  # atomic: concurrent workers see the whole file or none
        self._approx[name] = verts
        return path

    def approximation(self, name: str) -> np.ndarray:
        """(V_sphere, 3) float32 mm: the deformed icosphere in the object's model frame."""
        if name not in self._approx:
            self.prepare([name])
        return self._approx[name]
