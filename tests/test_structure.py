"""The package's shape: an import graph without cycles, models that declare what they support,
abstract interfaces that refuse an incomplete model when it is built."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import aniso_cpd_jax as acpd
from aniso_cpd_jax.noise import NOISE_MODELS, NoiseModel
from aniso_cpd_jax.transforms import TRANSFORM_MODELS, TransformModel

PKG = Path(acpd.__file__).parent


def _module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, modules) -> set[str]:
    """Every package module ``path`` imports, at module level or inside a function
    (``from . import io`` imports the module ``aniso_cpd_jax.io``, not the package)."""
    mod = _module_name(path)
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if not target.startswith("aniso_cpd_jax"):
                continue
            subs = {f"{target}.{a.name}" for a in node.names}
            out |= subs & modules
            if subs - modules:  # names defined in the module ``target`` itself
                out.add(target)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("aniso_cpd_jax")}
    return out


def _graph():
    files = {_module_name(p): p for p in PKG.rglob("*.py")}
    return {m: {t for t in _imports(p, set(files)) if t in files and t != m}
            for m, p in files.items()}


def _cycle(graph):
    """A cycle of the graph as a list of modules, or None (depth-first search)."""
    state, stack = {}, []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                return stack[stack.index(t):] + [t]
            if t not in state:
                c = visit(t)
                if c:
                    return c
        state[m] = 2
        stack.pop()
        return None

    for m in sorted(graph):
        if m not in state:
            c = visit(m)
            if c:
                return c
    return None


def test_the_import_graph_has_no_cycle():
    """No module imports one that imports it back, directly or through others -- function-level
    imports included."""
    g = _graph()
    assert {"aniso_cpd_jax.api", "aniso_cpd_jax.io", "aniso_cpd_jax.result"} <= set(g)
    # a package __init__ imports its modules; none of them imports the package's __init__ back
    for m, ts in g.items():
        assert "aniso_cpd_jax" not in ts, f"{m} imports the package's __init__"
    assert _cycle(g) is None, _cycle(g)


def test_the_cycle_finder_finds_a_cycle():
    """The check above can fail: a graph with a -> b -> c -> a has a cycle."""
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_io_and_result_are_layered():
    """io (point files, safe writing) imports nothing of the package; result builds on io and the
    transform models; api builds on result (the cycle api <-> io is gone)."""
    g = _graph()
    assert g["aniso_cpd_jax.io"] == set()
    assert "aniso_cpd_jax.api" not in g["aniso_cpd_jax.result"]
    assert "aniso_cpd_jax.io" in g["aniso_cpd_jax.result"]
    assert "aniso_cpd_jax.result" in g["aniso_cpd_jax.api"]


def test_moved_names_say_where_they_went():
    from aniso_cpd_jax import io

    with pytest.raises(AttributeError, match="aniso_cpd_jax.result.load_result"):
        io.load_result  # noqa: B018
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        io.nothing  # noqa: B018


@pytest.mark.parametrize("name", sorted(TRANSFORM_MODELS))
def test_every_transform_declares_its_capabilities(name):
    """The registry is what register, the command line and saved results read: each model's
    declared capabilities agree with what register accepts."""
    import numpy as np

    cls = TRANSFORM_MODELS[name]
    assert cls.name == name and cls().name == name
    assert acpd.TRANSFORMS == tuple(TRANSFORM_MODELS)
    for noise in NOISE_MODELS:
        starts = cls.default_starts(noise)
        assert starts and set(starts) <= {"cold", "isotropic"}
    assert cls.saved_types, "a model must list its parameter types to be saved"
    X = np.random.default_rng(0).normal(size=(20, 3))
    kw = dict(transform=name, max_iter=2)
    if cls.kernel:
        acpd.register(X, X, low_rank=5, **kw)
    else:
        with pytest.raises(ValueError, match="low_rank"):
            acpd.register(X, X, low_rank=5, **kw)
    if not cls.scale_option:
        with pytest.raises(ValueError, match="scale"):
            acpd.register(X, X, scale=False, **kw)
    if not cls.rotation_init:
        for init in ("pca", "partial"):
            with pytest.raises(ValueError, match="init"):
                acpd.register(X, X, starts=acpd.Starts(init=init), **kw)


def test_the_command_line_offers_the_registry():
    from aniso_cpd_jax.cli import build_parser

    p = build_parser()
    sub = next(a for a in p._actions if a.dest == "cmd")
    reg = sub.choices["register"]
    t = next(a for a in reg._actions if a.dest == "transform")
    n = next(a for a in reg._actions if a.dest == "noise")
    assert tuple(t.choices) == tuple(TRANSFORM_MODELS)
    assert tuple(n.choices) == tuple(NOISE_MODELS)


def test_an_incomplete_model_fails_when_built():
    """Abstract interfaces: a transform or noise model missing a required method cannot be
    instantiated (not a NotImplementedError deep inside a trace)."""
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class NoApply(TransformModel):
        name: str = "broken"

        def init(self, Y, aux):
            return ()

        def update(self, *a):
            return ()

        def export(self, *a):
            return ()

        def apply_new(self, fitted, Z):
            return Z

        def inverse_new(self, fitted, Z, iters=20):
            return Z, Z

    with pytest.raises(TypeError, match="apply"):
        NoApply()

    @dataclass(frozen=True)
    class NoEig(NoiseModel):
        name: str = "broken"

        def update(self, S, Np, floor):
            return S / Np

        def n_params(self, d):
            return 1

        def basis(self, d, dtype):
            return None

        def to_params(self, Sigma):
            return None

    with pytest.raises(TypeError, match="eig"):
        NoEig()
