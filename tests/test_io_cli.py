"""Point files, saved registrations, the progress hook and the command line."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax import cli, datasets
from aniso_cpd_jax.io import PointFileError, load_points, save_points
from aniso_cpd_jax.result import describe_result

meshio = pytest.importorskip("meshio")


@pytest.fixture(scope="module")
def case():
    return datasets.synthetic_case(60, stds=(0.01, 0.01, 0.04), seed=5)


@pytest.mark.parametrize("ext", [".txt", ".xyz", ".csv", ".npy", ".npz", ".ply", ".obj", ".off",
                                 ".pcd"])
def test_point_files_round_trip(tmp_path, case, ext):
    p = tmp_path / f"pts{ext}"
    save_points(p, case.X)
    tol = 1e-6 if ext == ".pcd" else 0.0  # PCD stores float32
    np.testing.assert_allclose(load_points(p), case.X, rtol=0, atol=tol)


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # meshio's STL sniffing
def test_text_with_header_binary_ply_and_mesh_faces(tmp_path, case):
    rows = "\n".join(",".join(f"{float(v):.17g}" for v in r) for r in case.X)
    (tmp_path / "h.csv").write_text("x,y,z\n" + rows)
    np.testing.assert_allclose(load_points(tmp_path / "h.csv"), case.X)
    (tmp_path / "c.txt").write_text(rows)  # commas in a .txt, no header: every row kept
    np.testing.assert_allclose(load_points(tmp_path / "c.txt"), case.X)
    (tmp_path / "h.xyz").write_text("# x y z\n" + rows.replace(",", " "))
    np.testing.assert_allclose(load_points(tmp_path / "h.xyz"), case.X)
    tri = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]])
    src = tmp_path / "m.ply"
    meshio.write(str(src), meshio.Mesh(case.Y[:5], [("triangle", tri)]), binary=True)
    np.testing.assert_allclose(load_points(src), case.Y[:5])
    for ext in (".ply", ".obj", ".off", ".stl"):
        out = tmp_path / f"o{ext}"
        save_points(out, case.Y[:5] + 1.0, like=src)
        m = meshio.read(str(out))
        np.testing.assert_array_equal(m.cells[0].data, tri)  # the faces are kept
        np.testing.assert_allclose(load_points(out), case.Y[:5] + 1.0, atol=1e-6)


def test_point_file_errors_name_the_file(tmp_path):
    (tmp_path / "empty.txt").write_text("")
    (tmp_path / "nan.txt").write_text("1 2 3\n4 nan 6\n")
    (tmp_path / "words.txt").write_text("hello world\nfoo bar\n")
    np.savez(tmp_path / "two.npz", a=np.zeros((3, 3)), b=np.ones((3, 3)))
    (tmp_path / "bad.ply").write_text("not a ply")
    (tmp_path / "p.xyzw").write_text("1 2 3")
    cases = [("missing.txt", "no such file"), ("empty.txt", "no points"), ("nan.txt", "NaN"),
             ("words.txt", "not a table of numbers"), ("two.npz", "points"),
             ("bad.ply", "cannot read"),
             ("p.xyzw", "unknown point-file extension")]
    for name, msg in cases:
        with pytest.raises(PointFileError, match=msg) as e:
            load_points(tmp_path / name)
        assert name in str(e.value)
    save_points(tmp_path / "two_d.txt", np.zeros((4, 2)))
    with pytest.raises(PointFileError, match="dimension 2, expected 3"):
        load_points(tmp_path / "two_d.txt", dim=3)
    with pytest.raises(PointFileError, match="STL"):
        save_points(tmp_path / "x.stl", np.zeros((4, 3)))


@pytest.mark.parametrize("opts", [dict(), pytest.param(dict(low_rank=15), marks=pytest.mark.slow),
                                  dict(transform="rigid"),
                                  pytest.param(dict(transform="affine"), marks=pytest.mark.slow),
                                  dict(transform="rigid+nonrigid", starts=("cold",)),
                                  dict(downsample=acpd.Downsample(80, refine=5))])
def test_saved_result_transforms_like_the_original(tmp_path, case, opts):
    r = acpd.register(case.X, case.Y, max_iter=25, **opts)
    p = tmp_path / "fit.npz"
    r.save(p)
    loaded = acpd.load_result(p)
    Z = np.random.default_rng(0).standard_normal((17, 3))
    np.testing.assert_array_equal(np.asarray(loaded.transform(Z)), np.asarray(r.transform(Z)))
    np.testing.assert_array_equal(np.asarray(loaded.moved), np.asarray(r.moved))
    assert loaded.starts == r.starts and loaded.tmodel == r.tmodel
    assert int(loaded.n_iter) == int(r.n_iter)
    with pytest.raises(PointFileError):
        acpd.load_result(tmp_path / "missing.npz")


@pytest.mark.slow
def test_progress_callback(case):
    """Concrete inputs: the hook is called between compiled chunks with increasing iterations,
    the history's objective at each and the last iteration of every start; under grad (traced
    inputs) once per iteration from inside the program."""
    calls = []

    def hook(it, E, std):
        calls.append((it, E, np.asarray(std)))

    r = acpd.register(case.X, case.Y, callback=hook, starts=("cold",))
    its = [c[0] for c in calls]
    assert its == sorted(set(its)) and its[-1] == int(r.n_iter) - 1
    np.testing.assert_allclose([c[1] for c in calls], np.asarray(r.history)[its])
    assert calls[-1][2].shape == (3,) and np.all(np.diff(calls[-1][2]) >= 0)
    calls.clear()
    both = acpd.register(case.X, case.Y, callback=hook)  # two starts: two runs reported
    its = [c[0] for c in calls]
    ends = [its[k] for k in range(len(its)) if k + 1 == len(its) or its[k + 1] <= its[k]]
    assert ends == [int(n) - 1 for n in np.asarray(both.start_iters)]
    # the result does not depend on the hook, and gradients still work
    np.testing.assert_array_equal(np.asarray(both.moved), np.asarray(acpd.register(case.X, case.Y).moved))
    calls.clear()
    g = jax.grad(lambda X: jnp.sum(acpd.register(X, case.Y, callback=hook, max_iter=10,
                                                 starts=("cold",)).moved))(jnp.asarray(case.X))
    assert np.all(np.isfinite(np.asarray(g)))
    n10 = int(acpd.register(case.X, case.Y, max_iter=10, starts=("cold",)).n_iter)
    assert [c[0] for c in calls] == list(range(n10))
    with pytest.raises(ValueError, match="callback"):
        acpd.register(case.X, case.Y, callback=3)


def test_cli_register_transform_info(tmp_path, case, capsys, monkeypatch):
    monkeypatch.setenv("ACPD_CACHE_DIR", "off")
    X, Y, fit = tmp_path / "X.txt", tmp_path / "Y.ply", tmp_path / "fit.npz"
    save_points(X, case.X)
    save_points(Y, case.Y)
    out = tmp_path / "moved.ply"
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "-s", str(fit)]) == 0
    err = capsys.readouterr().err
    assert "iteration" in err and "written to" in err
    moved = load_points(out)
    res = acpd.load_result(fit)
    np.testing.assert_allclose(moved, np.asarray(res.moved), atol=1e-12)
    again = tmp_path / "again.npy"
    assert cli.main(["transform", str(fit), str(Y), "-o", str(again), "-q"]) == 0
    np.testing.assert_allclose(np.load(again), moved, atol=1e-10)
    assert cli.main(["info", str(out)]) == 0
    assert f"{len(case.Y)} points, dimension 3" in capsys.readouterr().out
    # not converged: said so; still exit 0
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--max-iter", "2", "-q"]) == 0
    assert "did not converge" in capsys.readouterr().err


def test_cli_errors_and_exit_codes(tmp_path, case, capsys, monkeypatch):
    monkeypatch.setenv("ACPD_CACHE_DIR", "off")
    X = tmp_path / "X.txt"
    save_points(X, case.X)
    (tmp_path / "bad.txt").write_text("1 2 3\n4 5 inf\n")
    save_points(tmp_path / "flat.txt", case.X[:, :2])
    for argv in (["register", str(X), str(tmp_path / "bad.txt"), "-o", "m.txt"],
                 ["register", str(X), str(tmp_path / "nope.txt"), "-o", "m.txt"],
                 ["register", str(X), str(tmp_path / "flat.txt"), "-o", "m.txt"],
                 ["transform", str(X), str(X), "-o", "m.txt"],
                 ["register", str(X), str(X), "-o", str(tmp_path / "m.txt"), "-w", "1.5", "-q"]):
        assert cli.main(argv) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith("aniso-cpd: error:") and len(err.splitlines()) == 1, err
    for argv in (["register", str(X)], ["register", str(X), str(X), "-o", "m", "--low-rank", "x"],
                 ["frobnicate"]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2
    capsys.readouterr()


def test_cli_size_rule():
    assert cli._size_rule(1000, 1000, "auto", "auto") == (None, None)
    assert cli._size_rule(8000, 8000, "auto", "auto") == (cli.AUTO_RANK, None)
    assert cli._size_rule(100_000, 50_000, "auto", "auto") == (cli.AUTO_RANK, cli.AUTO_DOWNSAMPLE)
    assert cli._size_rule(100_000, 50_000, "exact", "none") == (None, None)
    assert cli._size_rule(2000, 30_000, 40, 1500) == (40, 1500)
    assert cli.cache_dir() is None or os.path.isabs(cli.cache_dir())


@pytest.mark.slow
def test_cli_x_cov_file(tmp_path, capsys, monkeypatch):
    """--x-cov reads per-point covariances (.npy (N, d, d) or text of d*d columns) and gives
    register(x_cov=...)'s result; a wrong row count is a one-line error."""
    monkeypatch.setenv("ACPD_CACHE_DIR", "off")
    c = datasets.heteroscedastic_case(n=50, seed=2)
    X, Y = tmp_path / "X.txt", tmp_path / "Y.txt"
    save_points(X, c.X)
    save_points(Y, c.Y)
    np.save(tmp_path / "C.npy", c.x_cov)
    np.savetxt(tmp_path / "C.txt", c.x_cov.reshape(len(c.X), 9))
    ref = np.asarray(acpd.register(c.X, c.Y, x_cov=c.x_cov, max_iter=20).moved)
    for cov in ("C.npy", "C.txt"):
        out = tmp_path / f"moved_{cov}.txt"
        assert cli.main(["register", str(X), str(Y), "-o", str(out), "--x-cov",
                         str(tmp_path / cov), "--max-iter", "20", "--pad", "none", "-q"]) == 0
        np.testing.assert_allclose(load_points(out), ref, atol=1e-8)
    np.savetxt(tmp_path / "short.txt", np.ones(10))
    assert cli.main(["register", str(X), str(Y), "-o", str(tmp_path / "m.txt"), "--x-cov",
                     str(tmp_path / "short.txt"), "-q"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("aniso-cpd: error:") and "50 rows" in err


def _case_files(tmp_path, c):
    """FIXED and MOVING text files of a generated case, and an output path."""
    X, Y, out = tmp_path / "X.txt", tmp_path / "Y.txt", tmp_path / "m.txt"
    save_points(X, c.X)
    save_points(Y, c.Y)
    return X, Y, out


@pytest.mark.slow
def test_cli_geodesic_kernel(tmp_path, monkeypatch):
    """--geodesic K registers with GeodesicKernel(neighbors=K) (0: MOVING's mesh faces) and
    says so in the saved fit; --geodesic 1 is a one-line error."""
    monkeypatch.setenv("ACPD_CACHE_DIR", "off")
    c = datasets.synthetic_case(60, seed=3)
    X, Y, out = _case_files(tmp_path, c)
    fit = tmp_path / "fit.npz"
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--geodesic", "6",
                     "--transform", "rigid+nonrigid", "--max-iter", "15", "--pad", "none",
                     "-q", "-s", str(fit)]) == 0
    ref = acpd.register(c.X, c.Y, kernel=acpd.GeodesicKernel(neighbors=6),
                        transform="rigid+nonrigid", max_iter=15)
    np.testing.assert_allclose(load_points(out), np.asarray(ref.moved), atol=1e-8)
    assert "6-nearest-neighbour graph" in describe_result(fit)
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--geodesic", "1", "-q"]) == 1


@pytest.mark.slow
def test_cli_geodesic_mesh_downsampled(tmp_path, monkeypatch):
    """--geodesic 0 --downsample K on a mesh file: the kernel on K kept points, every moving
    point written, equal to register(kernel=GeodesicKernel(faces=F), downsample=K); --refine
    with it is a one-line error."""
    meshio = pytest.importorskip("meshio")
    monkeypatch.setenv("ACPD_CACHE_DIR", "off")
    n = 16
    g = np.linspace(-1, 1, n)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    Yp = np.stack([gx.ravel(), gy.ravel(), 0.3 * np.sin(2 * gx.ravel())], 1)
    F = [[i * n + j, (i + 1) * n + j, i * n + j + 1] for i in range(n - 1) for j in range(n - 1)]
    F += [[i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1]
          for i in range(n - 1) for j in range(n - 1)]
    F = np.asarray(F)
    Xp = Yp + 0.05 * np.stack([np.sin(Yp[:, 1]), np.cos(Yp[:, 0]), 0 * Yp[:, 0]], 1)
    Y, X, out = tmp_path / "y.obj", tmp_path / "x.txt", tmp_path / "out.txt"
    meshio.write_points_cells(str(Y), Yp, [("triangle", F)])
    save_points(X, Xp)
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--geodesic", "0",
                     "--downsample", "120", "--max-iter", "15", "--pad", "none", "-q"]) == 0
    ref = acpd.register(Xp, Yp, kernel=acpd.GeodesicKernel(faces=F), downsample=120,
                        max_iter=15)
    got = load_points(out)
    assert got.shape == Yp.shape
    np.testing.assert_allclose(got, np.asarray(ref.moved), atol=1e-8)
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--geodesic", "0",
                     "--downsample", "120", "--refine", "5", "-q"]) == 1


@pytest.mark.slow
def test_cli_surface_cov(tmp_path, monkeypatch):
    """--surface-cov TS registers with x_cov = surface_covariances(FIXED, tangent_scale=TS)."""
    monkeypatch.setenv("ACPD_CACHE_DIR", "off")
    c = datasets.synthetic_case(60, seed=3)
    X, Y, out = _case_files(tmp_path, c)
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--surface-cov", "0.5",
                     "--max-iter", "15", "-q"]) == 0
    C = acpd.surface_covariances(c.X, tangent_scale=0.5)
    ref = acpd.register(c.X, c.Y, x_cov=C, max_iter=15)
    np.testing.assert_allclose(load_points(out), np.asarray(ref.moved), atol=1e-8)


@pytest.mark.slow
def test_cli_coarse_start(tmp_path, capsys, monkeypatch):
    """--coarse K runs register(starts=Starts(coarse=K)): the starts on K points of each set,
    then the chosen fit on all points, with its own progress phase and summary; 'none' and
    bad values."""
    monkeypatch.setenv("ACPD_CACHE_DIR", "off")
    c = datasets.synthetic_case(120, seed=4)
    X, Y, out = _case_files(tmp_path, c)
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--coarse", "90",
                     "--max-iter", "10", "--pad", "none"]) == 0
    err = capsys.readouterr().err
    assert "iterations on 90 points of each set, then" in err and "on all points in" in err
    assert "all points:" in err and "compiling the full-resolution stage" in err
    ref = acpd.register(c.X, c.Y, starts=acpd.Starts(coarse=90), max_iter=10)
    np.testing.assert_allclose(load_points(out), np.asarray(ref.moved), atol=1e-8)
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--coarse", "none",
                     "--max-iter", "10", "--pad", "none", "-q"]) == 0
    full = acpd.register(c.X, c.Y, starts=acpd.Starts(coarse=None), max_iter=10)
    np.testing.assert_allclose(load_points(out), np.asarray(full.moved), atol=1e-8)
    with pytest.raises(SystemExit):
        cli.main(["register", str(X), str(Y), "-o", str(out), "--coarse", "1"])
    assert "--coarse" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_refine_and_estep(tmp_path, capsys, monkeypatch):
    """--downsample K --refine N --estep E run register(downsample=Downsample(K, refine=N),
    estep=E); with nothing downsampled --refine only prints a note."""
    monkeypatch.setenv("ACPD_CACHE_DIR", "off")
    c = datasets.synthetic_case(120, seed=4)
    X, Y, out = _case_files(tmp_path, c)
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--downsample", "90",
                     "--refine", "6", "--estep", "dense", "--max-iter", "10"]) == 0
    err = capsys.readouterr().err
    assert "iterations on 90 points of each set, then" in err
    ref = acpd.register(c.X, c.Y, downsample=acpd.Downsample(90, refine=6), estep="dense",
                        max_iter=10)
    np.testing.assert_allclose(load_points(out), np.asarray(ref.moved), atol=1e-8)
    assert cli.main(["register", str(X), str(Y), "-o", str(out), "--refine", "6",
                     "--max-iter", "5"]) == 0
    assert "--refine applies after a downsampled fit" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["register", str(X), str(Y), "-o", str(out), "--refine", "-1"])
