"""The package's shape, checked statically (docs/architecture.md): layers, one-way imports, no
private names across modules, no import cycles, stages that never branch on the dataset name,
short functions and a docstring on every module.

Each check is fed a small counter-example first, so that a check which cannot fail is caught too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from sgprep.config import DATASETS

PACKAGE = Path(__file__).resolve().parents[1] / "sgprep"

#: Lowest first: a module may import its own unit and the units before it, never one after it.
LAYERS = ("errors", "config", "io", "geometry", "datasets", "sample", "store", "products", "graphs", "features", "train",
          "baselines", "viz", "cli")
#: The synthetic input generator is a tool of the CLI and the tests, never a dependency of a stage.
ONLY_FOR_CLI = {"sample"}
#: Dataset-specific modules: only the dataset layer (and the sample writers of those layouts) import them.
READER_MODULES = ("sgprep.datasets.rscan", "sgprep.datasets.scannet", "sgprep.datasets.scannetpp")
MAY_KNOW_DATASETS = ("datasets", "config", "sample")
MAX_FUNCTION_LINES = 60
DATASET_NAMES = set(DATASETS)


def modules() -> dict[str, ast.Module]:
    """Dotted module name → parsed source, for every module of the package."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = ast.parse(path.read_text(), str(path))
    return out


def unit(module: str) -> str:
    """``sgprep.products.views`` → ``products``; the package's own ``__init__`` is ``errors``-level."""
    parts = module.split(".")
    if len(parts) == 1:
        return "errors"
    return "cli" if parts[1] == "__main__" else parts[1]


def imports(module: str, tree: ast.Module) -> list[tuple[str, list[str], int]]:
    """(imported sgprep module, names taken from it, line) of every import, lazy and dynamic ones
    included; ``from package import module`` counts as importing that module."""
    out = []
    package = module if _is_module(module, package=True) else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names if a.name.split(".")[0] == "sgprep"]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            if base.split(".")[0] == "sgprep":
                names = [a.name for a in node.names]
                out.append((base, [n for n in names if not _is_module(f"{base}.{n}")], node.lineno))
                out += [(f"{base}.{n}", [], node.lineno) for n in names if _is_module(f"{base}.{n}")]
        elif isinstance(node, ast.Call) and _dotted(node.func) in ("importlib.import_module", "import_module"):
            if node.args and isinstance(node.args[0], ast.Constant) and str(node.args[0].value).startswith("sgprep"):
                out.append((node.args[0].value, [], node.lineno))
    return out


def _is_module(module: str, package: bool = False) -> bool:
    path = PACKAGE.parent / module.replace(".", "/")
    return (path / "__init__.py").is_file() or (not package and path.with_suffix(".py").is_file())


def _dotted(node: ast.AST) -> str:
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return node.id if isinstance(node, ast.Name) else ""


def layer_violations(mods: dict[str, ast.Module]) -> list[str]:
    bad = []
    for name, tree in mods.items():
        mine = unit(name)
        for target, _, line in imports(name, tree):
            theirs = unit(target)
            if LAYERS.index(theirs) > LAYERS.index(mine) or (theirs in ONLY_FOR_CLI and mine not in (theirs, "cli")):
                bad.append(f"{name}:{line} ({mine}) imports {target} ({theirs})")
    return bad


def private_violations(mods: dict[str, ast.Module]) -> list[str]:
    """Private names reached from outside their object: ``from m import _x``, ``import m._x``,
    ``m._x``, ``obj._x`` or ``getattr(obj, "_x")`` on anything but ``self``/``cls``."""
    bad = []
    for name, tree in mods.items():
        for target, names, line in imports(name, tree):
            bad += [f"{name}:{line} imports {target}.{n}" for n in names if _private(n)]
            bad += [f"{name}:{line} imports {target}" for part in target.split(".") if _private(part)]
        # another library's documented underscore names (os._exit) are that library's business
        owners = {"self", "cls"} | {(a.asname or a.name) for node in ast.walk(tree) if isinstance(node, ast.Import)
                                    for a in node.names if not a.name.startswith("sgprep")}
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _private(node.attr) and _dotted(node.value) not in owners:
                bad.append(f"{name}:{node.lineno} reads .{node.attr} of another object")
            elif (isinstance(node, ast.Call) and _dotted(node.func) in ("getattr", "setattr") and len(node.args) > 1
                  and isinstance(node.args[1], ast.Constant) and _private(str(node.args[1].value))):
                bad.append(f"{name}:{node.lineno} reaches {node.args[1].value} by name")
    return bad


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def cycles(mods: dict[str, ast.Module]) -> list[list[str]]:
    """Strongly connected groups of more than one module in the import graph (Tarjan)."""
    graph = {name: sorted({t for t, _, _ in imports(name, tree) if t in mods and t != name})
             for name, tree in mods.items()}
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def dataset_branches(mods: dict[str, ast.Module]) -> list[str]:
    """Decisions on a dataset name outside the modules that may know datasets: comparisons
    (``==``, ``in`` a literal), ``match`` cases, dict keys; and imports of a dataset's own reader."""
    found = []
    for name, tree in mods.items():
        if unit(name) in MAY_KNOW_DATASETS:
            continue
        found += [f"{name}:{line} imports {target}" for target, _, line in imports(name, tree)
                  if target in READER_MODULES]
        for node in ast.walk(tree):
            if isinstance(node, ast.Compare):
                values = [node.left, *node.comparators]
                values += [e for v in values if isinstance(v, (ast.Tuple, ast.List, ast.Set)) for e in v.elts]
            elif isinstance(node, ast.Match):
                values = [v for case in node.cases for v in ast.walk(case.pattern)]
            elif isinstance(node, ast.Dict):
                values = [k for k in node.keys if k is not None]
            else:
                continue
            if any(isinstance(v, ast.Constant) and v.value in DATASET_NAMES for v in values):
                found.append(f"{name}:{node.lineno}")
    return found


def long_functions(mods: dict[str, ast.Module]) -> list[str]:
    return [f"{name}.{node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for name, tree in mods.items() for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]


def undocumented(mods: dict[str, ast.Module]) -> list[str]:
    return [name for name, tree in mods.items() if not ast.get_docstring(tree)]


# -- the checks, each first shown a counter-example ------------------------------------------
def _fake(**sources: str) -> dict[str, ast.Module]:
    return {name.replace("__", "."): ast.parse(src) for name, src in sources.items()}


def test_the_checks_catch_counter_examples():
    assert layer_violations(_fake(sgprep__io__ply="from sgprep.products.views import top_k"))
    assert layer_violations(_fake(sgprep__products__views="import sgprep.sample"))
    assert private_violations(_fake(sgprep__train__x="from sgprep.train.data import _stable_int"))
    assert private_violations(_fake(sgprep__datasets__check="def f(ds):\n    return ds._objects"))
    assert private_violations(_fake(sgprep__io__x="class A:\n    def f(self, b):\n        self._a = 1\n"
                                                  "        return b._a"))
    assert private_violations(_fake(sgprep__io__x="def f(ds):\n    return getattr(ds, '_objects')"))
    assert not private_violations(_fake(sgprep__io__x="class A:\n    def f(self):\n        self._a = 1\n"
                                                      "        return self._a"))
    assert cycles(_fake(sgprep__io__a="from sgprep.io.b import x", sgprep__io__b="from sgprep.io.a import y"))
    assert cycles(_fake(sgprep__io__ply="from sgprep.io import obj", sgprep__io__obj="from sgprep.io import ply"))
    assert layer_violations(_fake(sgprep__io__ply="from sgprep import products"))
    assert layer_violations(_fake(sgprep__products__views="from .. import sample"))
    assert layer_violations(_fake(sgprep__io__ply="import importlib\nimportlib.import_module('sgprep.train.data')"))
    assert dataset_branches(_fake(sgprep__products__x="def f(cfg):\n    return cfg.dataset == '3rscan'"))
    assert dataset_branches(_fake(sgprep__products__x="def f(cfg):\n    return cfg.dataset in ('3rscan',)"))
    assert dataset_branches(_fake(sgprep__products__x="def f(cfg):\n    match cfg.dataset:\n"
                                                      "        case 'scannet':\n            return 1"))
    assert dataset_branches(_fake(sgprep__products__x="F = {'3rscan': 1}"))
    assert dataset_branches(_fake(sgprep__graphs__x="from sgprep.datasets.rscan import LABELS_FILE"))
    assert long_functions(_fake(sgprep__io__x="def f():\n" + "    x = 1\n" * MAX_FUNCTION_LINES))
    assert undocumented(_fake(sgprep__io__x="x = 1"))


@pytest.fixture(scope="module")
def mods():
    found = modules()
    assert len(found) > 30 and "sgprep.cli" in found
    return found


def test_every_module_belongs_to_a_layer(mods):
    assert {unit(m) for m in mods} <= set(LAYERS)


def test_imports_only_point_down_the_pipeline(mods):
    assert layer_violations(mods) == []


def test_no_private_names_across_modules(mods):
    assert private_violations(mods) == []


def test_no_import_cycles(mods):
    assert cycles(mods) == []


def test_stages_do_not_branch_on_the_dataset_name(mods):
    assert dataset_branches(mods) == []


def test_functions_are_short(mods):
    assert long_functions(mods) == []


def test_every_module_says_what_it_does(mods):
    assert undocumented(mods) == []


# -- the Scan and Dataset protocols --------------------------------------------------------
@pytest.mark.parametrize("name", ["3rscan", "scannet"])
def test_both_readers_implement_the_protocols(name):
    from sgprep.datasets import open_dataset
    from sgprep.datasets.base import Dataset, ObjectChanges, Scan
    from sgprep.geometry.camera import Camera

    ds = open_dataset(name, PACKAGE.parent / "sample_data" / name)
    assert isinstance(ds, Dataset) and ds.name == name
    assert set(ds.splits("resplit")) == {"train", "val", "test"} and ds.predicates[0] == "none"
    assert {s for scans in ds.rooms().values() for s in scans} == set(ds.scan_ids())
    for scan_id in ds.scan_ids():
        scan = ds.scan(scan_id)
        assert isinstance(scan, Scan) and scan_id in ds.rooms()[scan.room_id]
        assert all(isinstance(c, Camera) for c in scan.cameras())
        assert isinstance(scan.changes(), ObjectChanges) and scan.axis_alignment().shape == (4, 4)
        reference = scan.reference()
        assert (reference is not None) == ds.has_reference
        if reference is not None:
            assert reference.room_id == scan.room_id and scan.to_reference.shape == (4, 4)
        relationships = scan.relationships()
        assert relationships is None or all(0 <= r.predicate < len(ds.predicates) for r in relationships)
        assert next(scan.frames()).sideways == ds.sideways


def test_a_reader_missing_a_protocol_member_is_not_a_scan():
    from sgprep.datasets.base import Scan

    class Partial:
        scan_id, folder, dataset, room_id, to_reference = "x", PACKAGE, None, "x", None

        def frames(self):
            return iter(())

    assert not isinstance(Partial(), Scan)
