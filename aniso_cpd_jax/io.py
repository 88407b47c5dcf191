"""Point-cloud files in and out, and safe writing of every output file.

``load_points(path)`` / ``save_points(path, P)`` by file extension:

* ``.txt`` ``.xyz`` ``.pts`` ``.asc`` -- one point per line, whitespace- or comma-separated
  (NumPy; a non-numeric header line is skipped);
* ``.csv`` -- comma-separated, optional header line (NumPy);
* ``.npy`` -- one (n, d) array; ``.npz`` -- the array named ``points`` or the only array (NumPy);
* ``.ply`` (ascii and binary), ``.obj``, ``.stl``, ``.off`` -- the vertices of a mesh or point
  cloud (meshio); ``save_points(..., like=mesh_file)`` writes the moved vertices with the faces
  of ``mesh_file``, so a registered mesh stays a mesh;
* ``.pcd`` -- PCL point clouds, ascii and binary (pypcd4).

``load_mesh(path)`` reads a mesh's vertices and triangles (for the geodesic kernel).

meshio and pypcd4 are the optional extra ``[io]``.  Why these: meshio reads and writes PLY, OBJ,
STL and OFF (and more) with their faces in one small pure-Python package on NumPy; plyfile does
PLY only; trimesh is larger and reorders or merges vertices of some meshes on load (which breaks
the point order that ``like=`` relies on); open3d is a several-hundred-MB binary.  pypcd4 is the
maintained PCD reader/writer (pypcd is unmaintained).

Every failure -- a missing or unreadable file, an unknown extension, no points, NaN or inf, the
wrong shape -- raises :class:`PointFileError` (a ``ValueError``) naming the file and the cause.

Writing is safe: every file is written to a temporary file in its own folder and renamed into
place once complete, so a failure (a full disk, an interrupted run) never leaves a truncated
file.  :func:`check_output` finds an unwritable path before any work is done, and
:class:`Outputs` writes several files as one unit (all or none), as the command line does.

Saved registrations (``save_result`` / ``load_result``) are in :mod:`aniso_cpd_jax.result`,
which writes them with this module's :class:`Outputs`; this module imports nothing of the
package's.
"""

from __future__ import annotations

import contextlib
import io as _pyio
import os
import re
import tempfile
import warnings
from pathlib import Path

import numpy as np

__all__ = ["PointFileError", "load_points", "save_points", "POINT_FORMATS", "FIGURE_FORMATS",
           "check_output", "Outputs", "is_saved_result", "load_mesh"]

TEXT = (".txt", ".xyz", ".pts", ".asc")
MESH = (".ply", ".obj", ".stl", ".off")
POINT_FORMATS = TEXT + (".csv", ".npy", ".npz") + MESH + (".pcd",)
#: what matplotlib writes without extra packages (``--plot``)
FIGURE_FORMATS = (".png", ".pdf", ".svg", ".jpg", ".jpeg")
#: names that moved to :mod:`aniso_cpd_jax.result` (see ``__getattr__``)
_MOVED = ("save_result", "load_result", "describe_result", "STATUS_TEXT", "RESULT_VERSION")


def __getattr__(name):
    if name in _MOVED:
        raise AttributeError(f"aniso_cpd_jax.io.{name} moved to aniso_cpd_jax.result.{name} "
                             f"(load_result and save_result are also aniso_cpd_jax.load_result "
                             f"and aniso_cpd_jax.save_result)")
    raise AttributeError(f"module 'aniso_cpd_jax.io' has no attribute {name!r}")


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
    """Silence a reader's own prints and warnings (meshio prints, and even exits, on bad files);
    yields the buffer that received them (the reader's own account of a failure)."""
    buf = _pyio.StringIO()
    with warnings.catch_warnings(), contextlib.redirect_stdout(buf), \
            contextlib.redirect_stderr(buf):
        warnings.simplefilter("ignore")
        yield buf


def _umask() -> int:
    m = os.umask(0)
    os.umask(m)
    return m


class Outputs:
    """Files written as one unit: each is written to a temporary file in its own folder and all
    are renamed into place only when every one is complete; on any failure none is left behind
    (neither a partial file nor an orphan of a unit that failed later).

        with Outputs() as out:
            save_points(out.stage("moved.ply"), P)
            res.save(out.stage("fit.npz"))

    A temporary file keeps its target's extension (the writers choose the format by it) and
    gets the permissions a new file would (0666 less the umask).
    """

    def __init__(self):
        self._staged: list[tuple[Path, Path]] = []

    def stage(self, path) -> Path:
        """A temporary path to write ``path``'s content to (created empty, in its folder)."""
        target = Path(path)
        folder = target.parent
        try:
            fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{target.name}.",
                                       suffix=target.suffix)
        except OSError as e:
            raise PointFileError(f"{path}: cannot write in the folder {str(folder) or '.'} "
                                 f"({e.strerror or e})") from None
        os.close(fd)
        self._staged.append((Path(tmp), target))
        return Path(tmp)

    def commit(self) -> None:
        mode = 0o666 & ~_umask()
        try:
            for tmp, target in self._staged:
                if tmp.stat().st_size == 0:  # a writer that wrote nothing failed silently
                    raise PointFileError(f"{target}: nothing was written")
                os.chmod(tmp, mode)
            for tmp, target in self._staged:
                os.replace(tmp, target)
        except OSError as e:
            self.discard()
            raise PointFileError(f"{target}: cannot write ({e.strerror or e})") from None
        except BaseException:
            self.discard()
            raise
        self._staged = []

    def discard(self) -> None:
        for tmp, _ in self._staged:
            with contextlib.suppress(OSError):
                tmp.unlink()
        self._staged = []

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.commit()
        else:
            self.discard()
        return False


def _kind_formats(kind: str):
    return {"points": POINT_FORMATS, "result": (".npz",), "figure": FIGURE_FORMATS}[kind]


def check_output(path, kind: str = "points", *, like=None) -> Path:
    """Fail now, with a :class:`PointFileError` naming ``path`` and the cause, if ``path`` cannot
    be written as ``kind`` ("points", "result" or "figure"): an extension that kind has no
    writer for, a missing optional package, a path that is a folder, a folder that does not
    exist or where no file can be created.  The check creates and removes an empty temporary
    file in the folder, the same operation the real write starts with.  Returns the path."""
    p = Path(path)
    if p.is_dir():
        raise PointFileError(f"{path}: is a folder, not a file name")
    ext = _ext(p)
    formats = _kind_formats(kind)
    if ext not in formats:
        what = {"points": "point file", "result": "saved registration",
                "figure": "figure"}[kind]
        raise PointFileError(f"{path}: a {what} must end in one of {', '.join(formats)}"
                             f"{'' if ext else ' (no extension given)'}")
    if kind == "points" and ext in MESH:
        _need("meshio", path)
        if ext == ".stl" and like is None:
            raise PointFileError(f"{path}: STL stores triangles only; write .ply, .obj or .off "
                                 f"for points, or register a mesh to keep its faces")
    if kind == "points" and ext == ".pcd":
        _need("pypcd4", path)
    if kind == "figure":
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise PointFileError(f"{path}: a figure needs matplotlib "
                                 f"(pip install 'aniso_cpd_jax[plot]')") from None
    folder = p.parent
    if not folder.is_dir():
        raise PointFileError(f"{path}: the folder {folder} does not exist")
    if p.exists() and not os.access(p, os.W_OK):
        raise PointFileError(f"{path}: the file exists and is not writable")
    probe = Outputs()
    probe.stage(p)
    probe.discard()
    return p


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
    raise PointFileError(f"{path}: not a table of numbers: {_text_problem(path, delimiter)}")


def _text_problem(path, delimiter) -> str:
    """The first line that breaks the table (for the error message)."""
    split = (lambda ln: ln.replace(",", " ").split()) if delimiter is None else \
        (lambda ln: [f.strip() for f in ln.split(delimiter)])
    width, first = None, None
    with open(path, errors="replace") as f:
        for k, line in enumerate(f, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            fields = split(line)
            try:
                [float(v) for v in fields]
            except ValueError:
                if first is None and k == 1:  # one header line is allowed
                    continue
                bad = next(v for v in fields if not _is_number(v))
                return f"line {k}: {bad[:30]!r} is not a number"
            if width is None:
                width, first = len(fields), k
            elif len(fields) != width:
                return f"line {k} has {len(fields)} values, line {first} had {width}"
    return "no rows of numbers"


def _is_number(v: str) -> bool:
    try:
        float(v)
    except ValueError:
        return False
    return True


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
        pts = meshio.read(str(path)).points
        if ext == ".ply":
            n = _ply_vertex_count(path)
            if n is not None and n != len(pts):
                raise PointFileError(f"{path}: cannot read it as a .ply file: its header declares "
                                     f"{n} vertices, the file holds {len(pts)} (a truncated or "
                                     f"corrupt file)")
        return pts
    if ext == ".pcd":
        pypcd4 = _need("pypcd4", path)
        pc = pypcd4.PointCloud.from_path(str(path))
        fields = [f for f in ("x", "y", "z") if f in pc.fields]
        if len(fields) < 2:
            raise PointFileError(f"{path}: no x/y/z fields (fields: {', '.join(pc.fields)})")
        return pc.numpy(tuple(fields))
    raise PointFileError(f"{path}: unknown point-file extension {ext!r}; known: "
                         f"{', '.join(POINT_FORMATS)}")


def _ply_vertex_count(path) -> int | None:
    """The vertex count a PLY header declares (None if the header cannot be read)."""
    with open(path, "rb") as f:
        for _ in range(200):
            line = f.readline()
            if not line or line.strip() == b"end_header":
                return None
            words = line.split()
            if len(words) == 3 and words[:2] == [b"element", b"vertex"]:
                try:
                    return int(words[2])
                except ValueError:
                    return None
    return None


def load_points(path, *, dim: int | None = None) -> np.ndarray:
    """Read an (n, d) float64 array of points from ``path`` (format by extension, see module).

    dim: the dimension the points must have (e.g. 3); None accepts any d >= 1.  Mesh vertices
    stored in 3-D with a zero third column are returned as they are (d = 3).
    """
    p = Path(path)
    _check_input(p)
    if p.suffix.lower() == ".npz" and is_saved_result(p):
        raise PointFileError(f"{path}: a saved registration, not a point file (use it with "
                             f"'aniso-cpd transform' or load_result)")
    try:
        with _quiet() as said:
            A = _read(p)
    except PointFileError:
        raise
    except (Exception, SystemExit) as e:  # noqa: BLE001 - any reader failure: one clear error
        raise PointFileError(f"{path}: cannot read it as a {p.suffix} file: "
                             f"{_reader_failure(e, said.getvalue())}") from None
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


def load_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (``.ply``, ``.obj``, ``.stl``, ``.off``; meshio): (vertices (n, d)
    float64, triangles (n_faces, 3) int64), the vertices as :func:`load_points` returns them.
    Quadrilaterals are split into two triangles; a file with no triangles or quads raises
    :class:`PointFileError`.  For ``register(kernel=GeodesicKernel(faces=...))``."""
    p = Path(path)
    if _ext(p) not in MESH:
        raise PointFileError(f"{path}: a mesh file is one of {', '.join(sorted(MESH))}")
    P = load_points(p)
    meshio = _need("meshio", p)
    with _quiet():
        m = meshio.read(str(p))
    tris = []
    for block in m.cells:
        c = np.asarray(block.data)
        if block.type == "triangle":
            tris.append(c)
        elif block.type == "quad":
            tris += [c[:, [0, 1, 2]], c[:, [0, 2, 3]]]
    if not tris:
        raise PointFileError(f"{path}: no triangles or quadrilaterals (a point cloud?)")
    F = np.concatenate(tris).astype(np.int64)
    if F.min() < 0 or F.max() >= len(P):
        raise PointFileError(f"{path}: a face refers to a vertex out of range")
    return P, F


def _check_input(p: Path) -> None:
    if p.is_dir():
        raise PointFileError(f"{p}: is a folder, not a file")
    if not p.exists():
        raise PointFileError(f"{p}: no such file")
    if not os.access(p, os.R_OK):
        raise PointFileError(f"{p}: not readable (permission denied)")


def _reader_failure(e: BaseException, said: str) -> str:
    """One line on why a reader failed, without the reader's internals."""
    lines = [ln.strip() for ln in said.splitlines() if ln.strip()]
    if isinstance(e, SystemExit) or not str(e):  # meshio explains on stdout, then exits
        told = [ln for ln in lines if not ln.lower().startswith("error: couldn't read")]
        return (told[0] if told else "not a file of this format").rstrip(".")
    msg = str(e).splitlines()[0]
    if re.search(r"buffer size must be a multiple|cannot reshape|not enough|unexpected end",
                 msg, re.I):
        return "its data are shorter than its header says (a truncated or corrupt file)"
    return msg


def save_points(path, P, *, like=None) -> None:
    """Write the (n, d) points P to ``path`` (format by extension, see module).

    like: for mesh formats, a mesh file with the same vertices in the same order (e.g. the
    moving mesh that was registered): its faces are written with the new vertices.

    The file is written to a temporary file in the same folder and renamed when complete.
    """
    P = np.asarray(P, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] == 0:
        raise PointFileError(f"{path}: expected (n, d) points to write, got shape {P.shape}")
    if _ext(path) not in POINT_FORMATS:
        raise PointFileError(f"{path}: unknown point-file extension {_ext(path)!r}; known: "
                             f"{', '.join(POINT_FORMATS)}")
    with Outputs() as out:
        _write_points(out.stage(path), P, like, name=path)


def _write_points(path, P, like, name) -> None:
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
            meshio = _need("meshio", name)
            cells = []  # vertices only
            if like is None and ext == ".stl":
                raise PointFileError(f"{name}: STL stores triangles only; pass like=<mesh file> "
                                     f"with the faces, or use .ply / .obj / .off for points")
            if like is not None:
                with _quiet():
                    src = meshio.read(str(like))
                if len(src.points) != len(P):
                    raise PointFileError(f"{name}: {len(P)} points but the mesh {like} has "
                                         f"{len(src.points)} vertices")
                cells = [(c.type, c.data) for c in src.cells]
            pts = P if P.shape[1] == 3 else np.pad(P, ((0, 0), (0, 3 - P.shape[1])))
            with _quiet():
                meshio.write(str(path), meshio.Mesh(pts, cells))
        elif ext == ".pcd":
            pypcd4 = _need("pypcd4", name)
            if P.shape[1] != 3:
                raise PointFileError(f"{name}: .pcd needs 3-D points, got d = {P.shape[1]}")
            pypcd4.PointCloud.from_xyz_points(P).save(str(path))
        else:
            raise PointFileError(f"{name}: unknown point-file extension {ext!r}; known: "
                                 f"{', '.join(POINT_FORMATS)}")
    except PointFileError:
        raise
    except OSError as e:
        raise PointFileError(f"{name}: cannot write ({e.strerror or e})") from None
    except (Exception, SystemExit) as e:  # noqa: BLE001
        raise PointFileError(f"{name}: cannot write ({type(e).__name__}: {e})") from None


def is_saved_result(path) -> bool:
    """Whether ``path`` is an ``.npz`` written by :func:`save_result`."""
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            return "__header__.npy" in z.namelist()
    except (OSError, zipfile.BadZipFile):
        return False
