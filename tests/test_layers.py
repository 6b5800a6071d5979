"""The package's layers (docs/architecture.md): every import between jaxlns modules, at the
top or inside a function, points to the same layer or one below; no module imports a name
that another module keeps private; the modules import each other in no circle."""

from __future__ import annotations

import ast
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).resolve().parents[1] / "jaxlns"

#: the layers, lowest first: a module's layer is that of its longest listed prefix
LAYERS = {
    # 1. the model: problems, plans, regions, maps, the linear algebra they share, the
    #    options and request every method reads
    "jaxlns.io": 1, "jaxlns.problem": 1, "jaxlns.plan": 1, "jaxlns.options": 1,
    "jaxlns.dynamics": 1, "jaxlns.graph": 1, "jaxlns.assignment": 1, "jaxlns.route": 1,
    "jaxlns.infeasibility": 1,
    "jaxlns.maps": 1,
    # 2. the solvers: fixed-assignment QPs (Clarabel, batched JAX), the MIQP, the bound;
    #    the problem generators, which check their problems with Clarabel
    "jaxlns.qp": 2, "jaxlns.miqp": 2, "jaxlns.bound": 2, "jaxlns.length_bound": 2,
    "jaxlns.envs": 2, "jaxlns.envs3d": 2,
    # 3. the search
    "jaxlns.lns": 3, "jaxlns.bnb": 3,
    # 4. one entry point for every method (methods are registered by name, imported on first
    #    use) and many solves at once
    "jaxlns.solve": 4, "jaxlns.batch": 4,
    # 5. learning: its experts' labels come from solve and batch; the policy method
    "jaxlns.rl": 5,
    # 6. what sits on everything: jaxlns.compile, experiments, figures, the
    #    package's namespace
    "jaxlns.warmup": 6, "jaxlns.experiment": 6, "jaxlns.plot": 6,
    "jaxlns": 6,
    # 7. the command line
    "jaxlns.cli": 7, "jaxlns.__main__": 7,
}


def _modules() -> dict[str, Path]:
    out = {}
    for f in ROOT.rglob("*.py"):
        parts = f.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = f
    return out


def _layer(name: str) -> int:
    while name not in LAYERS:
        assert "." in name, f"{name} is in no layer: add it to LAYERS and docs/architecture.md"
        name = name.rsplit(".", 1)[0]
    return LAYERS[name]


def _imports(mods: dict[str, Path]):
    """(importer, imported module, name or None) for every import of a jaxlns module."""
    for m, f in mods.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                    and node.module.split(".")[0] == "jaxlns":
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    if sub in mods:
                        yield m, sub, None
                    else:
                        yield m, node.module, a.name
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == "jaxlns":
                        yield m, a.name, None


MODS = _modules()
EDGES = [(a, b, n) for a, b, n in _imports(MODS) if a != b]


def test_every_module_has_a_layer():
    for m in MODS:
        _layer(m)


def test_imports_point_down():
    up = sorted({f"{a} ({_layer(a)}) imports {b} ({_layer(b)})" for a, b, _ in EDGES
                 if _layer(b) > _layer(a)
                 # a package's __init__ re-exports its own modules
                 and not b.startswith(a + ".")})
    assert not up, "\n".join(up)


def test_no_private_names_across_modules():
    private = sorted({f"{a} takes {n} from {b}" for a, b, n in EDGES
                      if n is not None and n.startswith("_") and not n.startswith("__")})
    assert not private, "\n".join(private)


def test_no_import_circle():
    G = nx.DiGraph((a, b) for a, b, _ in EDGES if b in MODS)
    cycles = [c for c in nx.simple_cycles(G) if len(c) > 1]
    assert not cycles, cycles[:3]


#: what a function may import lazily: libraries that take long to import, optional ones, and
#: the POSIX-only fcntl
SLOW = {"fcntl", "jax", "jaxlib", "cvxpy", "flax", "optax", "matplotlib", "pyscipopt", "clarabel",
        "ray", "scipy", "highspy", "networkx", "gurobipy", "PIL", "yaml", "orbax", "tqdm", "pydot",
        "fastpathplanning", "pydrake", "mpl_toolkits"}


def _targets(node, m):
    """The jaxlns modules and third-party top-level packages an import statement names."""
    if isinstance(node, ast.ImportFrom):
        if node.level or not node.module:
            return []
        if node.module.split(".")[0] != "jaxlns":
            return [node.module.split(".")[0]]
        return [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in MODS else node.module
                for a in node.names]
    return [a.name if a.name.split(".")[0] == "jaxlns" else a.name.split(".")[0]
            for a in node.names]


def _slow_at_import() -> dict[str, set[str]]:
    """For each module, the slow libraries that importing it imports (module-level imports,
    followed through jaxlns modules and their parent packages)."""
    direct = {}
    for m, f in MODS.items():
        tree = ast.parse(f.read_text())
        names = set()
        for node in tree.body:
            stmts = [node] if isinstance(node, ast.Import | ast.ImportFrom) else \
                [n for n in ast.walk(node) if isinstance(n, ast.Import | ast.ImportFrom)] \
                if isinstance(node, ast.Try) else []
            for s in stmts:
                names.update(_targets(s, m))
        direct[m] = names
    out = {}
    for m in MODS:
        seen, todo, slow = set(), [m], set()
        while todo:
            x = todo.pop()
            if x in seen:
                continue
            seen.add(x)
            if "." in x and x.rsplit(".", 1)[0] in MODS:
                todo.append(x.rsplit(".", 1)[0])
            for d in direct.get(x, ()):
                if d in MODS:
                    todo.append(d)
                elif d in SLOW:
                    slow.add(d)
        out[m] = slow
    return out


def test_imports_inside_functions_save_import_time():
    """An import inside a function must keep a slow library out of its module's import (JAX,
    cvxpy...): anything else belongs at the top of the module."""
    slow = _slow_at_import()
    lazy = []
    for m, f in MODS.items():
        for fn in ast.walk(ast.parse(f.read_text())):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node in ast.walk(fn):
                if not isinstance(node, ast.Import | ast.ImportFrom):
                    continue
                for t in _targets(node, m):
                    gain = (slow[t] if t in MODS else {t} & SLOW) - slow[m]
                    if not gain and (t in MODS or t not in SLOW):
                        lazy.append(f"{m}:{node.lineno} imports {t} inside a function")
    assert not lazy, "\n".join(sorted(set(lazy)))
