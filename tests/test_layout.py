"""Layout rules of the package: short functions, and imports that only go down the layer order.

Layers, lowest first; a module may import its own top-level subpackage and any lower layer, never a
higher one, so each layer can be read, tested and changed without the ones above it.
"""

from __future__ import annotations

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "cocoa_jax"
MAX_FUNCTION_LINES = 100
LAYERS = (
    ("prng", "run_io", "sharding", "chunks", "optim"),  # utilities
    ("data",),
    ("envs",),
    ("fused_bilinear", "mixed_precision"),
    ("fused_bilinear_pallas",),  # the fused head's Mosaic GPU kernels, over fused_bilinear
    ("networks",),
    ("dynamics",),
    ("cocoa",),
    ("algos",),
    ("evaluation",),
    ("behavior",),
    ("datagen",),
    ("train",),  # cocoa_jax/train.py or the cocoa_jax/train/ package
)
LAYER = {name: i for i, names in enumerate(LAYERS) for name in names}


def _sources() -> list[tuple[pathlib.Path, ast.Module]]:
    return [(p, ast.parse(p.read_text(), str(p))) for p in sorted(PACKAGE.rglob("*.py"))]


def _rel(path: pathlib.Path) -> str:
    return str(path.relative_to(PACKAGE.parent))


def _top(path: pathlib.Path) -> str | None:
    """The top-level module a file belongs to (``train`` for ``train.py`` and ``train/...``); None for
    the package's own ``__init__``."""
    first = path.relative_to(PACKAGE).parts[0]
    return None if first == "__init__.py" else first.removesuffix(".py")


def _absolute(path: pathlib.Path, node: ast.ImportFrom) -> str:
    """The absolute module of a ``from ... import`` (relative imports resolved against ``path``)."""
    if node.level == 0:
        return node.module or ""
    package = list(path.relative_to(PACKAGE.parent).parts[:-1])  # a file's package is its folder
    base = package[: len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _is_submodule(name: str) -> bool:
    return (PACKAGE / name).is_dir() or (PACKAGE / f"{name}.py").is_file()


def _imported_tops(path: pathlib.Path, node: ast.AST) -> list[str]:
    """Top-level ``cocoa_jax`` modules an import statement reaches (function-local imports included)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    elif isinstance(node, ast.ImportFrom):
        module = _absolute(path, node)
        if module == "cocoa_jax":  # `from cocoa_jax import data`: the submodules among the names
            names = [f"cocoa_jax.{a.name}" for a in node.names if _is_submodule(a.name)]
        else:
            names = [module]
    else:
        return []
    return [n.split(".")[1] for n in names if n.startswith("cocoa_jax.")]


def _imports() -> list[tuple[pathlib.Path, ast.AST, str | None, str]]:
    """(file, import node, the file's top-level module, an imported top-level module) for every import."""
    return [
        (path, node, _top(path), target)
        for path, tree in _sources()
        for node in ast.walk(tree)
        for target in _imported_tops(path, node)
    ]


def test_no_function_is_longer_than_the_limit():
    long = []
    for path, tree in _sources():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{_rel(path)}:{node.lineno} {node.name}: {lines} lines")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them):\n" + "\n".join(long)


def test_every_module_has_a_layer():
    tops = {_top(p) for p, _ in _sources()} | {t for _, _, _, t in _imports()}
    unknown = sorted(t for t in tops - {None} if t not in LAYER)
    assert not unknown, f"top-level modules missing from LAYERS in {__file__}: {unknown}"


def test_imports_only_go_to_lower_layers():
    bad = []
    for path, node, src, target in _imports():
        if src is None or src not in LAYER or target not in LAYER or target == src:
            continue  # the package root, unknown modules (test_every_module_has_a_layer), own subpackage
        if LAYER[target] >= LAYER[src]:
            bad.append(
                f"{_rel(path)}:{node.lineno}: `{ast.unparse(node)}`: {src} (layer {LAYER[src]}) imports "
                f"{target} (layer {LAYER[target]})"
            )
    assert not bad, "imports of a same or higher layer:\n" + "\n".join(bad)


def test_layer_rules_see_every_import_form():
    """The rules' import reader on each import form, function-local and relative ones included."""
    src = PACKAGE / "behavior" / "select.py"
    tree = ast.parse(
        "import cocoa_jax.datagen.collect\n"
        "from cocoa_jax import envs, networks as n\n"
        "from cocoa_jax.data.tasks import x\n"
        "def f():\n    from ..datagen import collect\n    from . import policy_io\n"
        "import numpy\nimport cocoa_jax\nfrom cocoa_jax import __version__\n"
    )
    got = [t for node in ast.walk(tree) for t in _imported_tops(src, node)]
    assert sorted(got) == sorted(["datagen", "envs", "networks", "data", "datagen", "behavior"])
