"""Restricted unpicklers: a pickle can run code, so every class it names is checked.

Two readers:
- `load_mano_pickle(path)`: the user's MANO_RIGHT.pkl / MANO_LEFT.pkl (Python 2, latin1). The
  chumpy classes such a file names are mapped to data-only stand-ins (`ChumpyStandIn`) and
  evaluated to numpy arrays by `chumpy_to_numpy`; scipy.sparse csc/csr matrices become
  `SparseStandIn` (data, indices, indptr, shape). Every other class is refused.
- `load_meta_pickle(path)`: HO-3D meta pickles: numpy arrays, dtypes, scalars and builtin
  containers only.

A refused class raises `UnsafePickleError` naming the file and the class. A truncated or corrupt
pickle raises `PickleFormatError` naming the file.
"""
from __future__ import annotations

import io
import os
import pickle
from typing import Any, Callable

import numpy as np

from sgf_jax.io.files import DataFileError

try:  # NumPy 2 moved the private modules; pickles name the NumPy 1 paths.
    from numpy._core import multiarray as _multiarray
except ImportError:  # pragma: no cover - NumPy 1
    from numpy.core import multiarray as _multiarray


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle named a class outside the allow-list."""


class PickleFormatError(DataFileError):
    """A pickle file is missing, truncated or corrupt."""


# ---------------------------------------------------------------------------------------------
# Stand-ins (hold data, run nothing)

class ChumpyStandIn:
    """Data-only stand-in for a chumpy object; `kind` is the chumpy class name it replaces.

    `state` is the pickled `__dict__` (e.g. {'x': ndarray} for chumpy.ch.Ch, {'a', 'idxs',
    'preferred_shape'} for chumpy.reordering.Select). Nothing is computed until
    `chumpy_to_numpy`, which only knows a fixed set of array operations.
    """

    kind = "Ch"

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # never called by the unpickler
        self.state: dict = {}

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, dict):
            raise UnsafePickleError(f"chumpy {self.kind} state is {type(state).__name__}, not a dict")
        self.state = dict(state)

    def __repr__(self) -> str:
        return f"ChumpyStandIn({self.kind}, keys={sorted(self.state)})"


class SparseStandIn:
    """Data-only stand-in for scipy.sparse csc_matrix / csr_matrix (`fmt` 'csc' or 'csr')."""

    fmt = "csc"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state: dict = {}

    def __setstate__(self, state: Any) -> None:
        if not isinstance(state, dict):
            raise UnsafePickleError(f"scipy.sparse {self.fmt} state is not a dict")
        self.state = dict(state)

    def toarray(self) -> np.ndarray:
        """Dense (rows, cols) float64 array from data / indices / indptr."""
        s = self.state
        shape = s.get("_shape", s.get("shape"))
        if shape is None or not all(k in s for k in ("data", "indices", "indptr")):
            raise PickleFormatError(f"scipy.sparse {self.fmt} matrix lacks data/indices/indptr/shape")
        data = np.asarray(s["data"], np.float64)
        indices = np.asarray(s["indices"], np.int64)
        indptr = np.asarray(s["indptr"], np.int64)
        rows, cols = int(shape[0]), int(shape[1])
        major = cols if self.fmt == "csc" else rows
        if indptr.shape != (major + 1,) or indices.shape != data.shape or indptr[-1] != data.size:
            raise PickleFormatError(f"scipy.sparse {self.fmt} matrix of shape {shape} is inconsistent")
        out = np.zeros((rows, cols), np.float64)
        owner = np.repeat(np.arange(major), np.diff(indptr))  # (nnz,) column (csc) or row (csr)
        if self.fmt == "csc":
            np.add.at(out, (indices, owner), data)
        else:
            np.add.at(out, (owner, indices), data)
        return out


def _stand_in(base: type, attr: str, value: str) -> type:
    return type(f"{base.__name__}_{value}", (base,), {attr: value})


# chumpy classes that MANO / SMPL pickles name (module, class) -> operation kind.
_CHUMPY_CLASSES = {
    ("chumpy.ch", "Ch"): "Ch",
    ("chumpy.reordering", "Select"): "Select",
    ("chumpy.reordering", "Reshape"): "Reshape",
    ("chumpy.reordering", "transpose"): "transpose",
    ("chumpy.reordering", "Concatenate"): "Concatenate",
    ("chumpy.ch_ops", "add"): "add",
    ("chumpy.ch_ops", "subtract"): "subtract",
    ("chumpy.ch_ops", "multiply"): "multiply",
    ("chumpy.ch_ops", "divide"): "divide",
    ("chumpy.ch_ops", "negative"): "negative",
    ("chumpy.ch_ops", "dot"): "dot",
}
_CHUMPY_STAND_INS = {key: _stand_in(ChumpyStandIn, "kind", kind) for key, kind in _CHUMPY_CLASSES.items()}

_SPARSE_STAND_INS = {}
for _fmt in ("csc", "csr"):
    _cls = _stand_in(SparseStandIn, "fmt", _fmt)
    for _module in ("scipy.sparse", f"scipy.sparse.{_fmt}", f"scipy.sparse._{_fmt}"):
        _SPARSE_STAND_INS[(_module, f"{_fmt}_matrix")] = _cls
        _SPARSE_STAND_INS[(_module, f"{_fmt}_array")] = _cls


def _safe_reconstructor(cls: Any, base: Any, state: Any) -> Any:
    """copy_reg._reconstructor restricted to our stand-ins (protocol 0/1 pickles)."""
    if not (isinstance(cls, type) and issubclass(cls, (ChumpyStandIn, SparseStandIn))
            and base is object and state is None):
        raise UnsafePickleError(f"copy_reg._reconstructor called for {cls!r}")
    return cls.__new__(cls)


def _safe_codecs_encode(text: str, encoding: str = "utf-8") -> bytes:
    """_codecs.encode as Python 3 pickles use it for bytes (latin1 only)."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafePickleError(f"_codecs.encode with encoding {encoding!r}")
    return text.encode("latin1")


# numpy and builtin names that carry data only.
_NUMPY_AND_BUILTINS: dict[tuple[str, str], Any] = {}
for _module in ("numpy.core.multiarray", "numpy._core.multiarray"):
    _NUMPY_AND_BUILTINS[(_module, "_reconstruct")] = _multiarray._reconstruct
    _NUMPY_AND_BUILTINS[(_module, "scalar")] = _multiarray.scalar
for _name, _obj in (("ndarray", np.ndarray), ("dtype", np.dtype)):
    _NUMPY_AND_BUILTINS[("numpy", _name)] = _obj
_NUMPY_AND_BUILTINS[("numpy", "bool_")] = np.bool_
for _module in ("numpy.dtypes",):  # NumPy 2 pickles dtype classes, e.g. numpy.dtypes.Float64DType
    for _name in dir(np.dtypes):
        if _name.endswith("DType"):
            _NUMPY_AND_BUILTINS[(_module, _name)] = getattr(np.dtypes, _name)
for _module in ("__builtin__", "builtins"):
    for _name, _obj in (("set", set), ("frozenset", frozenset), ("list", list), ("dict", dict),
                        ("tuple", tuple), ("complex", complex), ("bytearray", bytearray),
                        ("slice", slice)):
        _NUMPY_AND_BUILTINS[(_module, _name)] = _obj
_NUMPY_AND_BUILTINS[("_codecs", "encode")] = _safe_codecs_encode
_NUMPY_AND_BUILTINS[("collections", "OrderedDict")] = dict


class _AllowListUnpickler(pickle.Unpickler):
    """Unpickler resolving only the (module, name) pairs in `allowed`."""

    def __init__(self, file: io.BufferedIOBase, path: str, allowed: dict[tuple[str, str], Any]):
        super().__init__(file, encoding="latin1")
        self._path = path
        self._allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        obj = self._allowed.get((module, name))
        if obj is None:
            raise UnsafePickleError(
                f"{self._path}: refusing to load class {module}.{name} (not on the allow-list; "
                "a pickle naming it could run code)")
        return obj


def _load(path: str | os.PathLike, allowed: dict[tuple[str, str], Any]) -> Any:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise PickleFormatError(f"{path}: pickle file not found")
    with open(path, "rb") as f:
        data = f.read()
    try:
        return _AllowListUnpickler(io.BytesIO(data), path, allowed).load()
    except UnsafePickleError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError,
            AttributeError, KeyError, UnicodeDecodeError, MemoryError) as e:
        raise PickleFormatError(f"{path}: corrupt or truncated pickle ({type(e).__name__}: {e})") from e


def load_meta_pickle(path: str | os.PathLike) -> Any:
    """Load an HO-3D meta pickle allowing only numpy arrays/dtypes/scalars and builtins."""
    return _load(path, _NUMPY_AND_BUILTINS)


def load_mano_pickle(path: str | os.PathLike) -> dict:
    """Load a MANO model pickle; chumpy / sparse values stay stand-ins (see `to_numpy`)."""
    allowed = {**_NUMPY_AND_BUILTINS, **_CHUMPY_STAND_INS, **_SPARSE_STAND_INS,
               ("copy_reg", "_reconstructor"): _safe_reconstructor,
               ("copyreg", "_reconstructor"): _safe_reconstructor}
    out = _load(path, allowed)
    if not isinstance(out, dict):
        raise PickleFormatError(f"{os.fspath(path)}: MANO pickle holds {type(out).__name__}, not a dict")
    return out


# ---------------------------------------------------------------------------------------------
# Evaluating the stand-ins

def _chumpy_eval(obj: Any, depth: int) -> np.ndarray:
    if depth > 64:
        raise PickleFormatError("chumpy expression nested deeper than 64")
    if not isinstance(obj, ChumpyStandIn):
        if isinstance(obj, SparseStandIn):
            return obj.toarray()
        return np.asarray(obj)
    s, kind = obj.state, obj.kind
    ev: Callable[[Any], np.ndarray] = lambda v: _chumpy_eval(v, depth + 1)

    def term(name: str) -> Any:
        if name not in s:
            raise PickleFormatError(f"chumpy {kind} lacks its term {name!r} (has {sorted(s)})")
        return s[name]

    if kind == "Ch":
        return np.asarray(term("x"))
    if kind == "Select":
        r = ev(term("a")).ravel()[np.asarray(term("idxs"))].copy()
        return r.reshape(s["preferred_shape"]) if "preferred_shape" in s else r
    if kind == "Reshape":
        return ev(term("a")).reshape(term("newshape"))
    if kind == "transpose":
        return np.ascontiguousarray(np.transpose(ev(term("a")), axes=s.get("axes")))
    if kind == "Concatenate":
        names = s.get("dterms") or sorted((k for k in s if k[:1] == "m" and k[1:].isdigit()),
                                          key=lambda k: int(k[1:]))
        return np.concatenate([ev(s[n]) for n in names], axis=term("axis"))
    if kind == "negative":
        return -ev(term("x"))
    binary = {"add": np.add, "subtract": np.subtract, "multiply": np.multiply,
              "divide": np.divide, "dot": np.dot}
    if kind in binary:
        return binary[kind](ev(term("a")), ev(term("b")))
    raise PickleFormatError(f"chumpy operation {kind} cannot be evaluated")  # pragma: no cover


def to_numpy(value: Any) -> np.ndarray:
    """ndarray from an ndarray, a chumpy stand-in expression or a sparse stand-in."""
    return _chumpy_eval(value, 0)
