"""Every code block of the README and the user guide runs, in float32 and in float64.

The blocks are read from the markdown files themselves (never copied here) and run in a fresh
Python process per dtype, as a user would paste them: JAX's default dtype (float32, x64 off) and
float64 (``jax_enable_x64`` on before the first block).  Python warnings are errors, so a block
that runs but warns (a dtype truncation, a deprecation) fails too.

* README.md: its Python blocks in order, in one namespace (the features continue from the quick
  start); the ``aniso-cpd`` lines of its shell blocks on generated PLY files.
* docs/index.md and each page of docs/guide/: each page in its own namespace, seeded with the
  README's quick start (the guide says its examples run once ``X`` and ``Y`` are point arrays;
  a page that sets up its own data overrides them).
* The exception: blocks fenced ``py`` instead of ``python`` need a launch of several processes
  (``jax.distributed``); they are compiled, not run, and only the batching page has them
  (tests/test_distributed.py runs that path with two processes).

The quick set runs the README's quick start alone in the default dtype and checks the
convergence promise (status 0 in at most 1.5x the float64 iterations, RMSE within 1.2x); the
rest is slow (about four minutes per dtype).
"""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
GUIDE = [ROOT / "docs" / "index.md", *sorted((ROOT / "docs" / "guide").glob("*.md"))]

FENCE = re.compile(r"^```(\w*)\s*$")


def code_blocks(path: Path, langs=("python",)):
    """[(first line number, code)] of the fenced blocks of ``path`` in one of ``langs``."""
    out, cur, lang, start = [], None, None, 0
    for i, line in enumerate(path.read_text().splitlines(), 1):
        m = FENCE.match(line.strip())
        if cur is None and m and m.group(1):
            lang, cur, start = m.group(1), [], i + 1
        elif cur is not None and line.strip() == "```":
            if lang in langs:
                out.append((start, "\n".join(cur) + "\n"))
            cur = None
        elif cur is not None:
            cur.append(line)
    assert cur is None, f"{path}: unclosed code fence at line {start - 1}"
    return out


def cli_lines(path: Path):
    """The ``aniso-cpd ...`` command lines of the shell blocks of ``path`` (comments dropped)."""
    out = []
    for start, code in code_blocks(path, ("bash", "sh", "shell", "console")):
        for k, line in enumerate(code.splitlines()):
            cmd = line.split("#", 1)[0].strip()
            if cmd.startswith("aniso-cpd "):
                out.append((start + k, shlex.split(cmd)[1:]))
    return out


# runs in the child process: argv[1] the JSON job, argv[2] "64" or "32"
RUNNER = r"""
import json, sys, time, traceback, warnings
with open(sys.argv[1]) as f:
    job = json.load(f)
if sys.argv[2] == "64":
    import jax
    jax.config.update("jax_enable_x64", True)
warnings.simplefilter("error")
base = {"__name__": "__main__"}
for line, code in job["seed"]:
    exec(compile(code, f"{job['seed_file']}:{line}", "exec"), base)
for page in job["pages"]:
    t0 = time.time()
    if sys.argv[2] == "64" or "jax" in sys.modules:  # a page may switch x64 on: back to the run's
        import jax
        jax.config.update("jax_enable_x64", sys.argv[2] == "64")
    ns = dict(base) if page["seeded"] else {"__name__": "__main__"}
    for line, code in page["blocks"]:
        tb = time.time()
        try:
            exec(compile(code, f"{page['file']}:{line}", "exec"), ns)
        except BaseException:
            print(f"FAILED: the block at {page['file']}:{line}", file=sys.stderr)
            traceback.print_exc()
            sys.exit(1)
        print(f"  {page['file']}:{line} {time.time() - tb:.1f} s")
    print(f"ok {page['file']} ({len(page['blocks'])} blocks, {time.time() - t0:.1f} s)")
"""


def _run(tmp_path, pages, x64: bool, seed=(), timeout=900):
    job = {"seed_file": "README.md", "seed": list(seed), "pages": pages}
    jf = tmp_path / "job.json"
    jf.write_text(json.dumps(job))
    rf = tmp_path / "runner.py"
    rf.write_text(RUNNER)
    env = dict(os.environ, PYTHONWARNINGS="error")
    env.pop("JAX_ENABLE_X64", None)
    env.pop("JAX_DISABLE_MOST_OPTIMIZATIONS", None)  # compiled as a user's process is
    r = subprocess.run([sys.executable, str(rf), str(jf), "64" if x64 else "32"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    print(r.stdout)
    return r.stdout


def _rel(p: Path) -> str:
    return str(p.relative_to(ROOT))


def test_the_docs_have_code_blocks():
    """The extraction sees the blocks (a change of fence style must not silently skip them)."""
    assert len(code_blocks(README)) >= 10
    assert sum(len(code_blocks(p)) for p in GUIDE) >= 25
    assert len(cli_lines(README)) >= 2
    for p in [README, *GUIDE]:
        for line, code in code_blocks(p, ("python", "py")):
            compile(code, f"{_rel(p)}:{line}", "exec")  # every block is valid Python
    # ``py`` fences mark the blocks that need a launch of several processes (they call
    # jax.distributed.initialize): compiled above, not run; only the batching page has them,
    # and tests/test_distributed.py runs that path with two processes
    for p in [README, *GUIDE]:
        n = len(code_blocks(p, ("py",)))
        assert n == (3 if p.name == "batching.md" else 0), (_rel(p), n)


def test_the_guide_lists_every_default_of_register():
    """The register page's call with every option at its default names every keyword of
    ``register`` with its actual default."""
    import ast
    import inspect

    import aniso_cpd_jax as acpd

    page = ROOT / "docs" / "guide" / "register.md"
    calls = [ast.parse(code).body[0].value for _, code in code_blocks(page)
             if "transform=" in code and "pad_to=" in code]
    assert len(calls) == 1
    shown = {k.arg: ast.literal_eval(k.value) for k in calls[0].keywords}
    params = inspect.signature(acpd.register).parameters
    actual = {k: p.default for k, p in params.items() if p.kind is p.KEYWORD_ONLY}
    assert shown == actual


QUICK_CHECK = r"""
import numpy as np
def rmse(r):
    return float(np.sqrt(np.mean(np.sum((np.asarray(r.moved) - case.X_clean) ** 2, axis=1))))
print(json.dumps({"dtype": str(res.moved.dtype), "status": int(res.status),
                  "n_iter": int(res.n_iter), "rmse": rmse(res)}))
"""


def test_readme_quick_start_in_the_default_dtype(tmp_path):
    """The README's quick start, pasted into a fresh process with JAX's defaults (float32):
    it converges (status 0) in at most 1.5x the float64 iterations, RMSE within 1.2x float64's."""
    quick = code_blocks(README)[:1]
    page = {"file": "README.md", "seeded": False,
            "blocks": quick + [(0, "import json\n" + QUICK_CHECK)]}
    got = {}
    for x64 in (False, True):
        d = tmp_path / str(x64)
        d.mkdir()
        out = _run(d, [page], x64)
        got[x64] = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
    f32, f64 = got[False], got[True]
    assert f32["dtype"] == "float32" and f64["dtype"] == "float64"
    assert f32["status"] == 0 and f64["status"] == 0, got
    assert f32["n_iter"] <= 1.5 * f64["n_iter"], got
    assert f32["rmse"] <= 1.2 * f64["rmse"], got


def _write_cli_files(folder: Path):
    """The files the README's command lines name, generated (a surface pair and new points)."""
    import numpy as np

    from aniso_cpd_jax import datasets, io

    # the README quick start's pair, so that the guide's file examples match its ``res``
    case = datasets.synthetic_case(500, stds=(0.01, 0.01, 0.05), seed=0)
    io.save_points(folder / "scan_fixed.ply", np.asarray(case.X))
    io.save_points(folder / "scan_moving.ply", np.asarray(case.Y))
    io.save_points(folder / "other_in_moving_frame.ply", np.asarray(case.Y[:50]) + 0.01)


@pytest.mark.slow
@pytest.mark.parametrize("x64", [False, True], ids=["float32", "float64"])
def test_readme_and_guide_blocks_run(tmp_path, x64):
    """Every Python block of the README (in order, one namespace), then of docs/index.md and
    each guide page (each in its own namespace seeded with the README's quick start), in one
    fresh process per dtype, without an exception or a warning.  The child compiles as a
    user's process does, with XLA's full optimisation: with it mostly off (as the quick suite
    compiles) the run is slower, since several blocks run many iterations, batches and
    gradients, which unoptimised code runs slowly (measured: docs/architecture.md)."""
    _write_cli_files(tmp_path)  # the files the command-line page reads
    pages = [{"file": "README.md", "seeded": False, "blocks": code_blocks(README)}]
    pages += [{"file": _rel(p), "seeded": True, "blocks": code_blocks(p)}
              for p in GUIDE if code_blocks(p)]
    # the float64 process ran 485 s beside a single other job and 858 s inside the slow suite
    # beside its other worker on a loaded host (2026-12-22): the timeout only catches a hang
    out = _run(tmp_path, pages, x64, seed=code_blocks(README)[:1], timeout=2400)
    for p in pages:
        assert f"ok {p['file']}" in out


@pytest.mark.slow
def test_readme_command_lines_run(tmp_path):
    """The README's ``aniso-cpd`` lines on generated PLY files: each exits 0 and writes what it
    names."""
    pytest.importorskip("meshio")
    _write_cli_files(tmp_path)
    for line, args in cli_lines(README):
        r = subprocess.run([sys.executable, "-m", "aniso_cpd_jax", *args], cwd=tmp_path,
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, f"README.md:{line} {args}: {r.stderr[-3000:]}"
        for flag in ("-o", "--save-result"):
            if flag in args:
                assert (tmp_path / args[args.index(flag) + 1]).is_file(), (line, flag)


BENCH_REF = re.compile(r"benchmarks/([A-Za-z0-9_]+\.py)")
BENCH_CMD = re.compile(r"python (?:-m )?benchmarks/([A-Za-z0-9_]+\.py)")


def _doc_files():
    return [README, *sorted((ROOT / "docs").rglob("*.md"))]


def test_every_benchmark_the_docs_name_exists():
    """Claims are traceable: every ``benchmarks/*.py`` the README or the docs name is in the
    repository (a renamed or deleted script fails here)."""
    named = {m for p in _doc_files() for m in BENCH_REF.findall(p.read_text())}
    assert len(named) >= 15
    missing = sorted(n for n in named if not (ROOT / "benchmarks" / n).is_file())
    assert not missing, missing


@pytest.mark.slow
def test_every_benchmark_command_in_the_docs_answers_help():
    """Every ``python benchmarks/<script>`` command of the README and the docs starts and prints its
    usage (``--help``: its arguments parse, its imports resolve)."""
    named = sorted({m for p in _doc_files() for m in BENCH_CMD.findall(p.read_text())})
    assert len(named) >= 15
    for n in named:
        r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / n), "--help"], cwd=ROOT,
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0 and "usage" in r.stdout.lower(), (n, r.stderr[-2000:])


@pytest.mark.slow
def test_the_readme_demo_runs(tmp_path):
    """The README's first command, ``python -m aniso_cpd_jax demo``, at a small size: it prints
    the table and writes the figure, and the anisotropic model recovers the demo's rotated noise
    (stds 0.01, 0.01, 0.05) to 15 % and its axes to 5 degrees (at 300 points the two models'
    RMSE are within a few per cent of each other, so RMSE is not the claim checked here)."""
    pytest.importorskip("matplotlib")
    setup = [c for _, c in code_blocks(README, ("bash",)) if "aniso_cpd_jax demo" in c]
    assert setup, "the README's set-up command changed"
    env = dict(os.environ, ACPD_CACHE_DIR="off")
    r = subprocess.run([sys.executable, "-m", "aniso_cpd_jax", "demo", "-n", "300", "-o",
                        "demo.png"], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "demo.png").stat().st_size > 10_000
    assert any(ln.startswith("anisotropic / isotropic RMSE") for ln in r.stdout.splitlines())
    row = [ln for ln in r.stdout.splitlines() if ln.startswith("anisotropic ")]
    assert row, r.stdout
    stds = np.array([float(v) for v in row[0].split("[")[1].split("]")[0].split()])
    angle = float(row[0].split("]")[1].split()[0])
    assert np.allclose(np.sort(stds), [0.01, 0.01, 0.05], rtol=0.15), row[0]
    assert angle < 5.0, row[0]
