"""The package's layering, read from the source with ``ast`` (nothing is imported or compiled).

- argparse only in the command layer (``asmc_jax/commands/``, ``asmc_jax/cli.py``);
- ``sys.argv`` read only there;
- an import inside a function only where it defers a heavy optional dependency, said on its line or the
  line above with the word ``deferred`` (a hidden import is how a circle between layers is dodged);
- the imports at module level run one way, bottom to top (``LAYERS``).
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "asmc_jax"

#: The layers, bottom to top; a module may import its own layer's package and the layers below it. Modules
#: at the top of the package (errors, io, data, style, progress, compile_cache, ...) are the bottom layer,
#: except those named here. Packages in one layer are peers: they do not import each other, except as
#: ``PEER_IMPORTS`` allows.
LAYERS = (
    ("",),  # the package's own helper modules
    ("model",),
    ("scenario",),  # formats, sampling, the interface profile, plant perturbation
    ("control",),  # control laws, the gains model, the reference trajectory
    ("sim",),
    ("drivers",),
    ("experiments", "tuning"),
    ("plots",),
    ("commands",),
    ("cli",),
)
#: (importer, imported) between peers, one way only: bench times the tuning loss, figures redraws the tuning
#: figures; tuning never imports experiments.
PEER_IMPORTS = {("experiments", "tuning")}

#: The word an import inside a function must carry (on its line or the line above).
DEFERRED = "deferred"


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
        yield path, ".".join(parts), path.name == "__init__.py"


def _tree(path):
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _unit(module: str) -> str:
    """The layer unit of a module of the package: its sub-package, or "" for a helper at the top."""
    parts = module.split(".")
    if len(parts) == 1:
        return ""
    top = parts[1]
    return top if (PACKAGE / top).is_dir() or top in ("cli", "plots") else ""


def _rank(unit: str) -> int:
    return next(i for i, layer in enumerate(LAYERS) if unit in layer)


def _command_layer(module: str) -> bool:
    return module == "asmc_jax.cli" or module.startswith("asmc_jax.commands")


def _parents(tree):
    parents = {}
    for node in ast.walk(tree):
        for child in ast.iter_child_nodes(node):
            parents[child] = node
    return parents


def _in_function(node, parents) -> bool:
    node = parents.get(node)
    while node is not None:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            return True
        node = parents.get(node)
    return False


def _imported(node, module: str, is_package: bool) -> list[str]:
    """The absolute names an import statement brings in (``from a import b`` as ``a.b`` and ``a``)."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:
        here = module.split(".") if is_package else module.split(".")[:-1]
        here = here[:len(here) - (node.level - 1)]
        base = ".".join(here + ([base] if base else []))
    return [base] + [f"{base}.{alias.name}" for alias in node.names]


def _imports(tree):
    return [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]


def test_argparse_only_in_the_command_layer():
    bad = []
    for path, module, is_package in _modules():
        if _command_layer(module):
            continue
        for node in _imports(_tree(path)):
            if any(name == "argparse" or name.startswith("argparse.") for name in _imported(node, module, is_package)):
                bad.append(f"{module}:{node.lineno}")
    assert not bad, f"argparse imported outside asmc_jax/commands and asmc_jax/cli: {bad}"


def test_sys_argv_only_in_the_command_layer():
    bad = []
    for path, module, is_package in _modules():
        if _command_layer(module):
            continue
        for node in ast.walk(_tree(path)):
            reads = (isinstance(node, ast.Attribute) and node.attr == "argv"
                     and isinstance(node.value, ast.Name) and node.value.id == "sys")
            reads |= isinstance(node, ast.ImportFrom) and node.module == "sys" and any(a.name == "argv" for a in node.names)
            if reads:
                bad.append(f"{module}:{node.lineno}")
    assert not bad, f"sys.argv read outside asmc_jax/commands and asmc_jax/cli: {bad}"


def test_imports_inside_functions_say_what_they_defer():
    bad = []
    for path, module, _ in _modules():
        lines = path.read_text(encoding="utf-8").splitlines()
        tree = _tree(path)
        parents = _parents(tree)
        for node in _imports(tree):
            if not _in_function(node, parents):
                continue
            here = lines[node.lineno - 1]
            above = lines[node.lineno - 2] if node.lineno > 1 else ""
            if DEFERRED not in here and DEFERRED not in above:
                bad.append(f"{module}:{node.lineno}: {here.strip()}")
    assert not bad, (f"imports inside functions without a comment saying '{DEFERRED}' (what heavy optional "
                     "dependency they defer), one per line:\n" + "\n".join(bad))


def test_imports_run_one_way():
    bad = []
    for path, module, is_package in _modules():
        unit = _unit(module)
        rank = _rank(unit)
        tree = _tree(path)
        parents = _parents(tree)
        for node in _imports(tree):
            if _in_function(node, parents):
                continue
            for name in _imported(node, module, is_package):
                # ``from asmc_jax import tuning`` names asmc_jax (skipped) and asmc_jax.tuning (checked)
                if not name.startswith("asmc_jax."):
                    continue
                other = _unit(name)
                if other == unit:
                    continue
                other_rank = _rank(other)
                if other_rank > rank or (other_rank == rank and (unit, other) not in PEER_IMPORTS):
                    bad.append(f"{module}:{node.lineno} ({unit or 'helpers'}) imports {name} ({other or 'helpers'})")
                    break  # one line per import statement
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


def test_applications_never_import_the_figures():
    """experiments and tuning return results; the commands draw the figures from them. Not even an import
    inside a function reaches asmc_jax.plots from there (deferring it would hide the data flowing upwards)."""
    bad = []
    for path, module, is_package in _modules():
        if _unit(module) not in ("experiments", "tuning"):
            continue
        for node in _imports(_tree(path)):
            if any(name == "asmc_jax.plots" or name.startswith("asmc_jax.plots.")
                   for name in _imported(node, module, is_package)):
                bad.append(f"{module}:{node.lineno}")
    assert not bad, f"experiments or tuning import asmc_jax.plots: {bad}"


def test_figures_never_import_the_commands():
    bad = []
    for path, module, is_package in _modules():
        if _unit(module) != "plots":
            continue
        for node in _imports(_tree(path)):
            if any(name.startswith(("asmc_jax.commands", "asmc_jax.cli")) for name in _imported(node, module, is_package)):
                bad.append(f"{module}:{node.lineno}")
    assert not bad, f"plots import the command layer: {bad}"
