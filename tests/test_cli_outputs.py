"""Safe outputs and precise messages of the command line and the file functions.

Every bad output path fails before any registration is computed and leaves no file; a write
that fails half-way (a full disk) leaves neither the partial file nor the other outputs of the
same run; each bad input gets one line naming the file and the cause.
"""

import errno
import os

import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import api, cli, datasets, result
from aniso_cpd_jax.io import PointFileError, load_points, save_points

meshio = pytest.importorskip("meshio")


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(60, stds=(0.01, 0.01, 0.04), seed=5)


@pytest.fixture
def files(tmp_path, case, monkeypatch):
    monkeypatch.setenv("ACPD_CACHE_DIR", "off")
    monkeypatch.chdir(tmp_path)
    save_points("fixed.ply", case.X)
    save_points("moving.ply", case.Y)
    (tmp_path / "adir").mkdir()
    return tmp_path


def _listing(folder):
    return sorted(p.name for p in folder.iterdir())


def _no_register(monkeypatch):
    """Fail the test if a registration starts (the CLI imports register from api at call time)."""
    def boom(*a, **k):
        raise AssertionError("the registration ran although an output path is bad")
    monkeypatch.setattr(api, "register", boom)


BAD_OUTPUTS = [
    (["-o", "nodir/moved.ply"], "the folder nodir does not exist"),
    (["-o", "adir"], "is a folder"),
    (["-o", "moved.xyzw"], "must end in one of"),
    (["-o", "moved.stl"], None),  # STL of a point set: needs faces -> passes only with a mesh
    (["-o", "moving.ply"], "would overwrite the input"),
    (["-o", "moved.ply", "--save-result", "fit.txt"], "saved registration must end in"),
    (["-o", "moved.ply", "--save-result", "nodir/fit.npz"], "does not exist"),
    (["-o", "moved.ply", "--save-result", "moved.ply"], "given to both"),
    (["-o", "moved.ply", "--plot", "adir"], "is a folder"),
    (["-o", "moved.ply", "--plot", "fig.tiffx"], "figure must end in"),
    (["-o", "moved.ply", "--plot", "nodir/fig.png"], "does not exist"),
]


@pytest.mark.parametrize("extra,msg", [b for b in BAD_OUTPUTS if b[1] is not None],
                         ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_bad_outputs_fail_before_computing_and_leave_nothing(files, capsys, monkeypatch, extra,
                                                             msg):
    before = _listing(files)
    _no_register(monkeypatch)
    assert cli.main(["register", "fixed.ply", "moving.ply", *extra]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("aniso-cpd: error:") and len(err.splitlines()) == 1, err
    assert msg in err, err
    assert _listing(files) == before


def test_transform_and_demo_check_their_output_first(files, capsys, monkeypatch):
    before = _listing(files)
    monkeypatch.setattr(result, "load_result", lambda *a: pytest.fail("loaded before checking -o"))
    assert cli.main(["transform", "fit.npz", "moving.ply", "-o", "nodir/x.ply"]) == 1
    assert "nodir does not exist" in capsys.readouterr().err
    monkeypatch.setattr(cli, "demo", lambda **k: pytest.fail("demo ran before checking -o"))
    assert cli.main(["demo", "-o", "nodir/demo.png"]) == 1
    assert "nodir does not exist" in capsys.readouterr().err
    assert _listing(files) == before


def test_a_failed_write_leaves_no_partial_or_orphaned_file(files, capsys, monkeypatch):
    """The disk fills while the saved registration is written (after the moved points): neither
    file appears, no temporary file stays, exit 1 with one line."""
    before = _listing(files)
    real = np.savez

    def full(path, **arrays):
        with open(path, "wb") as f:
            f.write(b"PK\x03\x04 partial")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(np, "savez", full)
    assert cli.main(["register", "fixed.ply", "moving.ply", "-o", "moved.ply",
                     "--save-result", "fit.npz", "-q"]) == 1
    err = capsys.readouterr().err.strip()
    assert "fit.npz" in err and "No space left on device" in err and len(err.splitlines()) == 1
    assert _listing(files) == before
    monkeypatch.setattr(np, "savez", real)
    # the same run with room to write: both files, nothing else
    assert cli.main(["register", "fixed.ply", "moving.ply", "-o", "moved.ply",
                     "--save-result", "fit.npz", "-q"]) == 0
    assert _listing(files) == sorted(before + ["fit.npz", "moved.ply"])


def test_save_points_is_atomic(tmp_path, case, monkeypatch):
    """A library write that fails keeps the old file intact and leaves no temporary file."""
    p = tmp_path / "pts.txt"
    save_points(p, case.X)
    old = p.read_bytes()

    def half(path, P, **k):
        with open(path, "w") as f:
            f.write("1 2 3\n")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(np, "savetxt", half)
    with pytest.raises(PointFileError, match="pts.txt: cannot write .No space left"):
        save_points(p, case.Y)
    assert p.read_bytes() == old
    assert _listing(tmp_path) == ["pts.txt"]


def test_written_files_get_normal_permissions(tmp_path, case):
    p = tmp_path / "pts.npy"
    save_points(p, case.X)
    mask = os.umask(0)
    os.umask(mask)
    assert (p.stat().st_mode & 0o777) == (0o666 & ~mask)


def test_input_messages_name_the_file_and_the_cause(files, capsys):
    """Each case of a bad input: one line, the file named, the cause in words (no reader
    internals such as SystemExit or buffer sizes)."""
    X = np.asarray(load_points("fixed.ply"))
    np.savetxt("flat.txt", X[:, :2])
    raw = (files / "fixed.ply").read_bytes()
    (files / "cut.ply").write_bytes(raw[:len(raw) // 3])  # an ascii PLY cut short
    meshio.write("bin.ply", meshio.Mesh(X, []), binary=True)
    raw = (files / "bin.ply").read_bytes()
    (files / "cutbin.ply").write_bytes(raw[:len(raw) - 100])  # a binary one
    (files / "junk.ply").write_text("hello\n")
    (files / "rag.txt").write_text("1 2 3\n4 5 6\n7 8\n")
    (files / "word.txt").write_text("x y z\n1 2 3\n4 five 6\n")
    cases = [
        (["register", "adir", "moving.ply", "-o", "m.ply"], "adir: is a folder"),
        (["register", "nofile.ply", "moving.ply", "-o", "m.ply"], "nofile.ply: no such file"),
        (["register", "flat.txt", "moving.ply", "-o", "m.ply"],
         "FIXED flat.txt has 2-D points, MOVING moving.ply 3-D"),
        (["register", "cut.ply", "moving.ply", "-o", "m.ply"],
         ("cut.ply: cannot read it as a .ply file: ", "(a truncated or corrupt file)")),
        (["register", "cutbin.ply", "moving.ply", "-o", "m.ply"],
         ("cutbin.ply: cannot read it as a .ply file: ", "(a truncated or corrupt file)")),
        (["register", "junk.ply", "moving.ply", "-o", "m.ply"], "junk.ply: cannot read it as a "
         ".ply file: Expected ply"),
        (["info", "rag.txt"], "rag.txt: not a table of numbers: line 3 has 2 values, line 1 had 3"),
        (["info", "word.txt"], "word.txt: not a table of numbers: line 3: 'five' is not a number"),
        (["transform", "moving.ply", "moving.ply", "-o", "m.ply"],
         "moving.ply: not a saved registration (a .ply file"),
    ]
    for argv, msg in cases:
        assert cli.main(argv) == 1, argv
        err = capsys.readouterr().err.strip()
        msgs = (msg,) if isinstance(msg, str) else msg
        assert len(err.splitlines()) == 1 and all(m in err for m in msgs), (argv, err)
        assert "SystemExit" not in err and "buffer size" not in err and "pickle" not in err


def test_info_on_a_saved_fit(files, capsys):
    assert cli.main(["register", "fixed.ply", "moving.ply", "-o", "moved.ply", "-s", "fit.npz",
                     "-q", "--beta", "1.5"]) == 0
    assert cli.main(["info", "fit.npz"]) == 0
    out = capsys.readouterr().out
    res = acpd.load_result("fit.npz")
    assert res.noise == "anisotropic"
    std, axes = res.noise_axes
    for text in ("a saved registration", "transform   nonrigid, exact kernel",
                 "noise model anisotropic", "60 moving (model), 60 fixed, dimension 3",
                 f"iterations  {int(res.n_iter)}; converged", f"'{res.start_name}' chosen",
                 "fixed       fixed.ply", "beta           1.5", "Sigma"):
        assert text in out, (text, out)
    assert f"{float(std[-1]):.6g}" in out
    # a saved fit is not a point file, and says so
    with pytest.raises(PointFileError, match="a saved registration, not a point file"):
        load_points("fit.npz")


def test_progress_explains_the_phases(files, capsys):
    assert cli.main(["register", "fixed.ply", "moving.ply", "-o", "moved.ply"]) == 0
    err = capsys.readouterr().err
    assert "compiling:" in err and "XLA builds the programs" in err
    assert "EM runs from 2 starts, one after the other" in err
    assert "start 1/2 'cold'" in err and "the noise model from the first iteration" in err
    assert "start 2/2 'isotropic'" in err and "CPD's isotropic noise" in err
    assert "finishing:" in err


def test_registration_figure_panels(case):
    """The figure: before, one panel per result, a colour bar beside the results (not over a
    panel), the noise-ellipsoid panel; labels carry the units; the view is X's principal
    frame (orthonormal, right-handed, widest axis first)."""
    matplotlib = pytest.importorskip("matplotlib")
    matplotlib.use("Agg")
    from aniso_cpd_jax.plot import plot_registration, principal_frame

    res = acpd.register(case.X, case.Y, max_iter=20)
    fig = plot_registration(case.X, case.Y, {"a": res, "b": res}, truth=case.X_clean,
                            true_cov=case.cov, units="mm")
    axes = fig.axes
    assert len(axes) == 5  # before, a, b, colour bar, noise
    cbar = axes[3]
    assert "error to the true position (mm)" in cbar.get_ylabel()
    assert axes[4].get_title() == "noise: 1-std ellipsoids (mm)"
    assert [t.get_text() for t in axes[4].get_legend().get_texts()] == ["true", "a", "b"]
    fig.canvas.draw()
    boxes = [a.get_window_extent() for a in axes]
    for k in (0, 1, 2, 4):
        assert not boxes[3].overlaps(boxes[k]), k
    rng = np.random.default_rng(0)
    P = rng.standard_normal((500, 3)) * np.array([0.2, 3.0, 1.0])  # widest along y
    c, A = principal_frame(P)
    np.testing.assert_allclose(A.T @ A, np.eye(3), atol=1e-12)
    assert np.linalg.det(A) > 0 and abs(A[1, 0]) > 0.99
    spread = ((P - c) @ A).std(0)
    assert spread[0] > spread[1] > spread[2]
