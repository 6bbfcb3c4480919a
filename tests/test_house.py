"""The shape of the house: imports point down (cli -> rotorreg, never back), no import circles inside the
library, the package imports light, and extension points are tables."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LIBRARY = ROOT / "rotorreg"


def _modules():
    for path in sorted(LIBRARY.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts.pop()
        yield ".".join(parts), path


def _imports(name: str, path: Path, *, top_level_only: bool):
    """Absolute names of the modules that ``path`` imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found = set()
    for node in nodes:
        if isinstance(node, ast.If) and top_level_only:      # `if TYPE_CHECKING:` blocks do not run
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            found.add(mod)
            found.update(f"{mod}.{alias.name}" for alias in node.names)
    return found


def test_the_library_never_imports_the_command_line():
    """Guards the arrow cli -> rotorreg: no module of the library imports rotorreg_cli or click, anywhere
    (also inside functions)."""
    offenders = []
    for name, path in _modules():
        for mod in _imports(name, path, top_level_only=False):
            if mod.split(".")[0] in ("rotorreg_cli", "click", "cli"):
                offenders.append(f"{name} imports {mod}")
    assert not offenders


def test_no_import_circle_inside_the_library():
    """Guards against circles like register -> robust -> register: the graph of module-level imports
    between library modules (and of function-level ones) has no cycle."""
    names = dict(_modules())
    for top_level_only in (True, False):
        graph = {}
        for name, path in names.items():
            deps = {m for m in _imports(name, path, top_level_only=top_level_only) if m in names and m != name}
            # `from . import x` inside package p names p and p.x; a package's own __init__ is not a dependency
            graph[name] = {d for d in deps if not name.startswith(d + ".") and d != "rotorreg"}
        state = {}
        for node in graph:
            if node not in state:
                _visit(graph, state, node, [node])


def _visit(graph, state, node, stack):
    """Depth-first search that raises on the first back edge (a circle)."""
    state[node] = 1
    for dep in graph[node]:
        if state.get(dep) == 1:
            raise AssertionError("import circle: " + " -> ".join(stack[stack.index(dep):] + [dep]))
        if dep not in state:
            _visit(graph, state, dep, stack + [dep])
    state[node] = 2


@pytest.mark.parametrize("statement", [
    "import rotorreg",
    "import rotorreg.batch",
    "from rotorreg.estimators import ESTIMATORS",
    "from rotorreg.robust import KERNELS",
    "import rotorreg.files",
])
def test_light_imports_load_no_numpy(statement):
    """Guards PEP 562 laziness: the package, the batch parent and the tables load no numpy or heavy library."""
    code = (f"{statement}; import sys; "
            "print([m for m in ('numpy', 'trimesh', 'open3d', 'rerun', 'plyfile', 'dask') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_public_names_resolve_lazily():
    import rotorreg

    for name in rotorreg.__all__:
        assert getattr(rotorreg, name) is not None, name
    assert callable(rotorreg.register) and callable(rotorreg.align_files)
    with pytest.raises(AttributeError):
        rotorreg.no_such_name  # noqa: B018


def test_every_estimator_returns_the_one_result_type():
    """Guards the estimator table: every entry's solver returns a CovarianceEstimate of the same fields,
    on a single problem and on a batch, and rotorreg.METHODS lists the table."""
    import numpy as np

    import rotorreg
    from rotorreg.estimators import ESTIMATORS, CovarianceEstimate

    assert tuple(ESTIMATORS) == rotorreg.METHODS
    rng = np.random.default_rng(3)
    P = rng.normal(size=(10, 3))
    B = P.T @ P
    b = tuple(float(v) for v in B.ravel())
    spp = sqq = float((P * P).sum())
    for name, entry in ESTIMATORS.items():
        est = entry.solve(b, spp, sqq, True)
        assert isinstance(est, CovarianceEstimate), name
        assert np.allclose(est.quaternion, (1, 0, 0, 0), atol=1e-12), name
        assert isinstance(est.gap, float) and est.gap > 0.1, name
        bb = tuple(np.full(4, v) for v in b)
        est = entry.solve(bb, np.full(4, spp), np.full(4, sqq), False)
        assert np.shape(est.gap) == (4,) and len(est.quaternion) == 4, name
