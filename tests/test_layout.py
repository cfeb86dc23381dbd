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
