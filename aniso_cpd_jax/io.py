"""Point-cloud files in and out, and saved registrations.

``load_points(path)`` / ``save_points(path, P)`` by file extension:

* ``.txt`` ``.xyz`` ``.pts`` ``.asc`` -- one point per line, whitespace- or comma-separated
  (NumPy; a non-numeric header line is skipped);
* ``.csv`` -- comma-separated, optional header line (NumPy);
* ``.npy`` -- one (n, d) array; ``.npz`` -- the array named ``points`` or the only array (NumPy);
* ``.ply`` (ascii and binary), ``.obj``, ``.stl``, ``.off`` -- the vertices of a mesh or point
  cloud (meshio); ``save_points(..., like=mesh_file)`` writes the moved vertices with the faces
  of ``mesh_file``, so a registered mesh stays a mesh;
* ``.pcd`` -- PCL point clouds, ascii and binary (pypcd4).

meshio and pypcd4 are the optional extra ``[io]``.  Why these: meshio reads and writes PLY, OBJ,
STL and OFF (and more) with their faces in one small pure-Python package on NumPy; plyfile does
PLY only; trimesh is larger and reorders or merges vertices of some meshes on load (which breaks
the point order that ``like=`` relies on); open3d is a several-hundred-MB binary.  pypcd4 is the
maintained PCD reader/writer (pypcd is unmaintained).

Every failure -- a missing or unreadable file, an unknown extension, no points, NaN or inf, the
wrong shape -- raises :class:`PointFileError` (a ``ValueError``) naming the file.

``save_result(path, res)`` / ``load_result(path)`` store a :class:`RegistrationResult` in one
``.npz`` file (arrays and a JSON header; no pickle), so that ``load_result(path).transform(Z)``
equals ``res.transform(Z)``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io as _pyio
import json
import warnings
from pathlib import Path

import numpy as np

__all__ = ["PointFileError", "load_points", "save_points", "load_result", "save_result",
           "POINT_FORMATS"]

TEXT = (".txt", ".xyz", ".pts", ".asc")
MESH = (".ply", ".obj", ".stl", ".off")
POINT_FORMATS = TEXT + (".csv", ".npy", ".npz") + MESH + (".pcd",)
RESULT_VERSION = 1


class PointFileError(ValueError):
    """A point file that cannot be read or written; the message names the file."""


def _ext(path) -> str:
    return Path(path).suffix.lower()


def _need(module: str, path):
    try:
        return __import__(module)
    except ImportError:
        raise PointFileError(f"{path}: reading/writing {_ext(path)} files needs the '{module}' "
                             f"package (pip install 'aniso_cpd_jax[io]')") from None


@contextlib.contextmanager
def _quiet():
    """Silence a reader's own prints and warnings (meshio prints, and even exits, on bad files)."""
    with warnings.catch_warnings(), contextlib.redirect_stdout(_pyio.StringIO()), \
            contextlib.redirect_stderr(_pyio.StringIO()):
        warnings.simplefilter("ignore")
        yield


def _read_text(path, delimiter):
    """A table of numbers: the given delimiter (None: whitespace, then commas), without and
    then with one header line skipped."""
    delims = (delimiter,) if delimiter else (None, ",")
    for skip in (0, 1):
        for delim in delims:
            try:
                return np.loadtxt(path, delimiter=delim, ndmin=2, skiprows=skip)
            except ValueError:
                continue
    raise PointFileError(f"{path}: not a table of numbers")


def _read(path):
    ext = _ext(path)
    if ext in TEXT:
        return _read_text(path, None)
    if ext == ".csv":
        return _read_text(path, ",")
    if ext == ".npy":
        return np.load(path, allow_pickle=False)
    if ext == ".npz":
        with np.load(path, allow_pickle=False) as z:
            keys = list(z.keys())
            if "points" in keys:
                return z["points"]
            if len(keys) == 1:
                return z[keys[0]]
            raise PointFileError(f"{path}: an .npz with several arrays ({', '.join(keys)}) needs "
                                 f"one named 'points'")
    if ext in MESH:
        meshio = _need("meshio", path)
        return meshio.read(str(path)).points
    if ext == ".pcd":
        pypcd4 = _need("pypcd4", path)
        pc = pypcd4.PointCloud.from_path(str(path))
        fields = [f for f in ("x", "y", "z") if f in pc.fields]
        if len(fields) < 2:
            raise PointFileError(f"{path}: no x/y/z fields (fields: {', '.join(pc.fields)})")
        return pc.numpy(tuple(fields))
    raise PointFileError(f"{path}: unknown point-file extension {ext!r}; known: "
                         f"{', '.join(POINT_FORMATS)}")


def load_points(path, *, dim: int | None = None) -> np.ndarray:
    """Read an (n, d) float64 array of points from ``path`` (format by extension, see module).

    dim: the dimension the points must have (e.g. 3); None accepts any d >= 1.  Mesh vertices
    stored in 3-D with a zero third column are returned as they are (d = 3).
    """
    p = Path(path)
    if not p.is_file():
        raise PointFileError(f"{path}: no such file")
    try:
        with _quiet():
            A = _read(p)
    except PointFileError:
        raise
    except (Exception, SystemExit) as e:  # noqa: BLE001 - any reader failure: one clear error
        why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        raise PointFileError(f"{path}: cannot read the {p.suffix} file ({why})") from None
    A = np.asarray(A)
    if A.dtype.kind not in "fiu":
        raise PointFileError(f"{path}: not numeric point data (dtype {A.dtype})")
    A = A.astype(np.float64)
    if A.ndim != 2:
        raise PointFileError(f"{path}: expected a table of points (n, d), got shape {A.shape}")
    if A.shape[0] == 0 or A.shape[1] == 0:
        raise PointFileError(f"{path}: no points")
    if not np.all(np.isfinite(A)):
        bad = int(np.sum(~np.all(np.isfinite(A), axis=1)))
        raise PointFileError(f"{path}: {bad} point(s) with NaN or inf coordinates")
    if dim is not None and A.shape[1] != dim:
        raise PointFileError(f"{path}: points have dimension {A.shape[1]}, expected {dim}")
    return A


def save_points(path, P, *, like=None) -> None:
    """Write the (n, d) points P to ``path`` (format by extension, see module).

    like: for mesh formats, a mesh file with the same vertices in the same order (e.g. the
    moving mesh that was registered): its faces are written with the new vertices.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] == 0:
        raise PointFileError(f"{path}: expected (n, d) points to write, got shape {P.shape}")
    ext = _ext(path)
    try:
        if ext in TEXT:
            np.savetxt(path, P, fmt="%.17g")
        elif ext == ".csv":
            np.savetxt(path, P, fmt="%.17g", delimiter=",")
        elif ext == ".npy":
            np.save(path, P)
        elif ext == ".npz":
            np.savez(path, points=P)
        elif ext in MESH:
            meshio = _need("meshio", path)
            cells = []  # vertices only
            if like is None and ext == ".stl":
                raise PointFileError(f"{path}: STL stores triangles only; pass like=<mesh file> "
                                     f"with the faces, or use .ply / .obj / .off for points")
            if like is not None:
                with _quiet():
                    src = meshio.read(str(like))
                if len(src.points) != len(P):
                    raise PointFileError(f"{path}: {len(P)} points but the mesh {like} has "
                                         f"{len(src.points)} vertices")
                cells = [(c.type, c.data) for c in src.cells]
            pts = P if P.shape[1] == 3 else np.pad(P, ((0, 0), (0, 3 - P.shape[1])))
            with _quiet():
                meshio.write(str(path), meshio.Mesh(pts, cells))
        elif ext == ".pcd":
            pypcd4 = _need("pypcd4", path)
            if P.shape[1] != 3:
                raise PointFileError(f"{path}: .pcd needs 3-D points, got d = {P.shape[1]}")
            pypcd4.PointCloud.from_xyz_points(P).save(str(path))
        else:
            raise PointFileError(f"{path}: unknown point-file extension {ext!r}; known: "
                                 f"{', '.join(POINT_FORMATS)}")
    except PointFileError:
        raise
    except (Exception, SystemExit) as e:  # noqa: BLE001
        raise PointFileError(f"{path}: cannot write ({type(e).__name__}: {e})") from None


# ---------------------------------------------------------------------------------------------
# saved registrations
# ---------------------------------------------------------------------------------------------

def _pack(prefix, x, arrays, meta):
    if x is None:
        meta[prefix] = {"kind": "none"}
    elif isinstance(x, tuple) and hasattr(x, "_fields"):
        meta[prefix] = {"kind": "namedtuple", "cls": type(x).__name__, "fields": list(x._fields)}
        for f in x._fields:
            _pack(f"{prefix}.{f}", getattr(x, f), arrays, meta)
    else:
        arrays[prefix] = np.asarray(x)
        meta[prefix] = {"kind": "array"}


def _namedtuples():
    from .transforms.affine import AffineParams
    from .transforms.nonrigid import NonrigidFitted, NonrigidParams
    from .transforms.rigid import RigidParams
    from .transforms.rigid_nonrigid import RigidNonrigidFitted, RigidNonrigidParams

    return {c.__name__: c for c in (AffineParams, NonrigidFitted, NonrigidParams, RigidParams,
                                    RigidNonrigidFitted, RigidNonrigidParams)}


def _unpack(prefix, arrays, meta, classes):
    import jax.numpy as jnp

    m = meta[prefix]
    if m["kind"] == "none":
        return None
    if m["kind"] == "namedtuple":
        cls = classes[m["cls"]]
        return cls(**{f: _unpack(f"{prefix}.{f}", arrays, meta, classes) for f in m["fields"]})
    return jnp.asarray(arrays[prefix])


def save_result(path, res) -> None:
    """Store a :class:`~aniso_cpd_jax.RegistrationResult` in an ``.npz`` file (no pickle)."""
    from .api import RegistrationResult

    if not isinstance(res, RegistrationResult):
        raise TypeError(f"save_result: expected a RegistrationResult, got {type(res).__name__}")
    arrays, meta = {}, {}
    for f in dataclasses.fields(res):
        if f.name in ("tmodel", "starts"):
            continue
        v = getattr(res, f.name)
        if f.name == "frame":
            for g in dataclasses.fields(v):
                _pack(f"frame.{g.name}", getattr(v, g.name), arrays, meta)
        else:
            _pack(f.name, v, arrays, meta)
    tm = res.tmodel
    header = {"version": RESULT_VERSION, "fields": meta, "starts": list(res.starts),
              "tmodel": {"cls": type(tm).__name__, "options": dataclasses.asdict(tm)}}
    arrays["__header__"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    p = Path(path)
    if p.suffix.lower() != ".npz":
        raise PointFileError(f"{path}: a saved registration is an .npz file")
    try:
        np.savez(p, **arrays)
    except OSError as e:
        raise PointFileError(f"{path}: cannot write ({e})") from None


def load_result(path):
    """Read a registration written by :func:`save_result` / ``RegistrationResult.save``."""
    from .api import Frame, RegistrationResult
    from .transforms.affine import Affine
    from .transforms.nonrigid import Nonrigid
    from .transforms.rigid import Rigid
    from .transforms.rigid_nonrigid import RigidNonrigid

    p = Path(path)
    if not p.is_file():
        raise PointFileError(f"{path}: no such file")
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.keys()}
        header = json.loads(bytes(arrays.pop("__header__")).decode())
    except Exception as e:  # noqa: BLE001
        raise PointFileError(f"{path}: not a saved registration ({type(e).__name__}: {e})") from None
    if header.get("version") != RESULT_VERSION:
        raise PointFileError(f"{path}: saved by an incompatible version ({header.get('version')})")
    meta, classes = header["fields"], _namedtuples()
    tms = {c.__name__: c for c in (Nonrigid, Rigid, Affine, RigidNonrigid)}
    tm = header["tmodel"]
    tmodel = tms[tm["cls"]](**tm["options"])
    names = {k.split(".")[0] for k in meta}
    vals = {n: _unpack(n, arrays, meta, classes) for n in names if n != "frame"}
    frame = Frame(**{g.name: _unpack(f"frame.{g.name}", arrays, meta, classes)
                     for g in dataclasses.fields(Frame)})
    return RegistrationResult(frame=frame, tmodel=tmodel, starts=tuple(header["starts"]), **vals)
