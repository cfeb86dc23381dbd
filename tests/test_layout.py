"""The package's layout rules, checked on its source."""
import ast
from pathlib import Path

import excavrl

PACKAGE = Path(excavrl.__file__).resolve().parent


def test_no_module_imports_another_modules_private_name():
    # A name with a leading underscore is its module's own: another module that needs it
    # needs a public function instead.
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom) and (node.level > 0 or (node.module or "").startswith("excavrl")):
                found += [f"{path.relative_to(PACKAGE)}:{node.lineno} imports {alias.name}" for alias in node.names
                          if alias.name.startswith("_") and not alias.name.startswith("__")]
    assert not found, found


def test_studies_use_only_public_names():
    # studies/ (beside the package) are written on the public API: no private module or name
    studies = Path(__file__).resolve().parents[1] / "studies"
    found = []
    for path in sorted(studies.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("excavrl"):
                names = [*node.module.split("."), *(alias.name for alias in node.names)]
            elif isinstance(node, ast.Import):
                names = [p for a in node.names if a.name.startswith("excavrl") for p in a.name.split(".")]
            elif isinstance(node, ast.Attribute):
                names = [node.attr]
            else:
                continue
            found += [f"{path.name}:{node.lineno} uses {n}" for n in names
                      if n.startswith("_") and not n.startswith("__")]
    assert not found, found


# The layers, bottom up: a module imports only from its own layer and those below it.
LAYERS = ("runtime", "terrains", "scene", "control", "primitives", "envs", "policies", "data", "learning", "report",
          "pipeline", "checks", "cli")


def _imported_layers(path: Path) -> set[tuple[int, str]]:
    """(line, top-level package of excavrl) of every import in `path`, lazy ones included."""
    rel = path.relative_to(PACKAGE)
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level > 0:
                parts = [*rel.parts[:-1][: len(rel.parts) - node.level], *(node.module or "").split(".")]
                parts = [p for p in parts if p] or [alias.name for alias in node.names]
            elif (node.module or "").startswith("excavrl."):
                parts = node.module.split(".")[1:]
            else:
                continue
            found.add((node.lineno, parts[0]))
        elif isinstance(node, ast.Import):
            found |= {(node.lineno, a.name.split(".")[1]) for a in node.names if a.name.startswith("excavrl.")}
    return found


def test_every_package_is_a_layer_and_imports_only_the_layers_below_it():
    tops = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    tops |= {p.stem for p in PACKAGE.glob("*.py") if p.stem not in ("__init__", "__main__")}
    assert tops == set(LAYERS), f"packages not in LAYERS (or gone): {tops ^ set(LAYERS)}"
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if len(rel.parts) == 1 and rel.stem not in LAYERS:
            continue  # excavrl/__init__.py: the package itself
        mine = LAYERS.index(rel.parts[0] if len(rel.parts) > 1 else rel.stem)
        upward += [f"{rel}:{line} imports {top}" for line, top in _imported_layers(path)
                   if top in LAYERS and LAYERS.index(top) > mine]
    assert not upward, upward
