"""The import structure: layers import only downward, no cycles, each module imports alone.

Layer order (ARCHITECTURE.md; a module may import its own layer and the layers below it):

    options, runtime, materials  <  scene  <  capture  <  transport  <  noise  <  imaging  <  io  <  plot
    <  api, checkpointing  <  cli, __main__, compare, studio  <  validation

``capture`` (the result object) sits below ``transport`` because the renderer builds captures;
``runtime`` (Dr.Jit backend choice and resource checks) is shared by transport and imaging, so
imaging never imports transport.

Two views of the graph: the static one (every ``import`` statement of every module, parsed, also
those inside functions) must go only downward and its module-level part must have no cycle; the
dynamic one (each module imported alone in a fresh interpreter) must load only modules of its
own layer or below. Run time: about 25 s on 2 shared cores (one interpreter per module, two in
parallel).
"""
from __future__ import annotations

import ast
import concurrent.futures
import inspect
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: (layer name, module-name prefixes) from the bottom up.
LAYERS = [
    ("base", ["refnlos.options", "refnlos.runtime", "refnlos.materials"]),
    ("scene", ["refnlos.scene"]),
    ("capture", ["refnlos.capture"]),
    ("transport", ["refnlos.transport"]),
    ("diff", ["refnlos.diff"]),           # differentiable bounce-3 model (issue #33)
    ("noise", ["refnlos.noise"]),
    ("imaging", ["refnlos.imaging"]),
    ("io", ["refnlos.io"]),
    ("plot", ["refnlos.plot"]),
    ("api", ["refnlos.api", "refnlos.checkpointing"]),
    ("apps", ["refnlos.cli", "refnlos.__main__", "refnlos.compare", "refnlos.studio",
              "refnlos.bench"]),
    ("validation", ["validation"]),
]


#: (importer prefix, imported prefix) pairs that are forbidden although they go downward:
#: imaging consumes captures from any source and never needs the engine (ARCHITECTURE.md).
FORBIDDEN = [("refnlos.imaging", "refnlos.transport"), ("refnlos.noise", "refnlos.transport")]


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def _rank(module: str):
    if module == "refnlos":  # the package facade: lazy re-exports of the api layer
        return [n for n, _ in LAYERS].index("api")
    best = None
    for i, (_, prefixes) in enumerate(LAYERS):
        for p in prefixes:
            if module == p or module.startswith(p + "."):
                if best is None or len(p) > best[1]:
                    best = (i, len(p))
    return None if best is None else best[0]


def _modules():
    """Module name → source file of every module of refnlos/ and validation/."""
    out = {}
    for pkg in ("refnlos", "validation"):
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).with_suffix("")
            if "_scenes" in rel.parts or "__pycache__" in rel.parts:
                continue
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _imports(name: str):
    """(imported module, line, module_level) of every internal import statement of ``name``."""
    tree = ast.parse(MODULES[name].read_text(encoding="utf-8"), str(MODULES[name]))
    package = name if _is_package(name) else name.rpartition(".")[0]
    top_level = set()

    def mark(nodes):  # module-level statements, including those in if/try blocks
        for n in nodes:
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                continue
            top_level.add(id(n))
            for field in ("body", "orelse", "finalbody", "handlers"):
                mark(getattr(n, field, []) or [])

    mark(tree.body)
    out = []
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            for a in node.names:  # `from pkg import submodule` imports the submodule
                sub = f"{mod}.{a.name}"
                targets.append(sub if sub in MODULES else mod)
        for t in targets:
            while t not in MODULES and "." in t:
                t = t.rpartition(".")[0]
            if t in MODULES:
                out.append((t, node.lineno, id(node) in top_level))
    return out


def _ancestors(name: str):
    parts = name.split(".")
    return {".".join(parts[:i]) for i in range(1, len(parts))}


def test_every_module_has_a_layer():
    assert [m for m in MODULES if _rank(m) is None] == []


def test_static_imports_go_only_downward():
    bad = []
    for name in MODULES:
        for target, line, _ in _imports(name):
            if target == name or target in _ancestors(name) or target == "refnlos":
                continue  # a package's own __init__ (lazy re-exports) is imported anyway
            if _rank(target) > _rank(name) or any(
                    _within(name, a) and _within(target, b) for a, b in FORBIDDEN):
                bad.append(f"{MODULES[name].relative_to(ROOT)}:{line} imports {target} "
                           f"({LAYERS[_rank(name)][0]} -> {LAYERS[_rank(target)][0]})")
    assert bad == [], "\n".join(bad)


def test_no_import_cycles():
    """Module-level imports form a DAG (parent packages, which Python imports first anyway,
    are not edges). Also checked with the lazy imports inside functions included."""
    for module_level_only in (True, False):
        graph = {m: sorted({t for t, _, top in _imports(m)
                            if (top or not module_level_only) and t != m
                            and t not in _ancestors(m)}) for m in MODULES}
        state, stack, cycles = {}, [], []

        def visit(m):
            state[m] = 1
            stack.append(m)
            for t in graph[m]:
                if state.get(t) == 1:
                    cycles.append(stack[stack.index(t):] + [t])
                elif t not in state:
                    visit(t)
            stack.pop()
            state[m] = 2

        for m in graph:
            if m not in state:
                visit(m)
        assert cycles == [], (module_level_only, [" -> ".join(c) for c in cycles])


def test_imaging_init_only_reexports():
    tree = ast.parse((ROOT / "refnlos" / "imaging" / "__init__.py").read_text())
    kinds = {type(n).__name__ for n in tree.body}
    assert kinds <= {"Expr", "ImportFrom", "Import", "Assign"}, kinds  # docstring, imports, __all__
    assigns = [n for n in tree.body if isinstance(n, ast.Assign)]
    assert [t.id for n in assigns for t in n.targets] == ["__all__"]


_PROBE = r"""
import json, sys, time
t0 = time.perf_counter()
import importlib
importlib.import_module(sys.argv[1])
print(json.dumps({"modules": sorted(m for m in sys.modules
                                    if m.split(".")[0] in ("refnlos", "validation", "drjit",
                                                           "scipy")),
                  "s": time.perf_counter() - t0}))
"""


def _import_alone(name: str):
    r = subprocess.run([sys.executable, "-c", _PROBE, name], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    return name, r.returncode, r.stdout, r.stderr


@pytest.fixture(scope="module")
def alone():
    """Module → the internal modules loaded by importing it alone in a fresh interpreter."""
    skip = {"refnlos.__main__"}  # runs the CLI when imported
    names = [m for m in MODULES if m not in skip]
    out = {}
    with concurrent.futures.ThreadPoolExecutor(max_workers=2) as ex:
        for name, rc, stdout, stderr in ex.map(_import_alone, names):
            assert rc == 0, f"import {name} alone failed:\n{stderr[-2000:]}"
            out[name] = json.loads(stdout.strip().splitlines()[-1])["modules"]
    return out


def test_each_module_imports_alone_and_loads_only_lower_layers(alone):
    bad = []
    for name, loaded in alone.items():
        for m in loaded:
            if m.split(".")[0] == "drjit" or m == "refnlos" or m in _ancestors(name):
                continue
            if m in MODULES and _rank(m) > _rank(name):
                bad.append(f"import {name} loads {m}")
    assert bad == [], "\n".join(bad)


def test_imaging_does_not_load_the_tracer_or_drjit(alone):
    for name in ("refnlos.imaging", "refnlos.imaging.backprojection", "refnlos.imaging.pipeline"):
        loaded = alone[name]
        assert not [m for m in loaded if m.startswith("refnlos.transport")], (name, loaded)
        assert "drjit" not in loaded, name  # Dr.Jit starts at the first kernel launch
    # the scene model is plain data; the facade, API and CLI start no Dr.Jit when imported
    plain = [m for m in MODULES if _within(m, "refnlos.scene")] + [
        "refnlos", "refnlos.api", "refnlos.cli", "refnlos.options", "refnlos.runtime",
        "refnlos.runtime.backend", "refnlos.runtime.resources", "refnlos.capture"]
    for name in plain:
        assert "drjit" not in alone[name], name


def test_package_imaging_and_cli_do_not_load_scipy(alone):
    """scipy (~0.15 s of a process start) is imported by the functions that use it."""
    for name in ("refnlos", "refnlos.api", "refnlos.cli", "refnlos.imaging",
                 "refnlos.imaging.pipeline", "refnlos.transport"):
        assert not [m for m in alone[name] if m.split(".")[0] == "scipy"], name


def test_cli_and_package_do_not_load_validation(alone):
    for name in MODULES:
        if not name.startswith("validation"):
            assert not [m for m in alone.get(name, []) if m.startswith("validation")], name


@pytest.mark.parametrize("api_name, impl", [
    ("render", "refnlos.transport.render:render"),
    ("render_progressive", "refnlos.transport.render:render_progressive"),
    ("render_fluence", "refnlos.transport.fluence:render_fluence"),
    ("add_noise", "refnlos.noise:add_noise"),
    ("reconstruct", "refnlos.imaging.pipeline:reconstruct"),
])
def test_api_shows_the_real_signature(api_name, impl):
    """``help(refnlos.render)`` lists the implementation's parameters, not ``**kwargs``."""
    import importlib

    import refnlos

    mod, _, fn = impl.partition(":")
    real = inspect.signature(getattr(importlib.import_module(mod), fn))
    shown = inspect.signature(getattr(refnlos, api_name))

    def key(sig):
        return [(p.name, p.kind, p.default) for p in sig.parameters.values()]

    assert key(shown) == key(real)
    assert len(shown.parameters) > 3
