"""Imports point down the package table: the wire contract (fdir/) needs only orjson and
jsonschema-rs, the simulator only numpy, numba, sgp4 and ppigrf (and neither the ground)."""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
ALLOWED = {
    "fdir": {"orjson", "jsonschema_rs"},
    "simulator": {"numpy", "numba", "sgp4", "ppigrf"},
}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("folder", sorted(ALLOWED))
def test_a_package_imports_only_what_it_may(folder):
    wrong = {}
    for path in sorted((ROOT / folder).glob("*.py")):
        for name in _imports(path):
            top = name.split(".")[0]
            if top in sys.stdlib_module_names or top in ALLOWED[folder]:
                continue
            if folder == "simulator" and name.startswith("fdir.simulator"):
                continue
            if folder == "fdir" and name.startswith("fdir.") and name.count(".") == 1 \
                    and (ROOT / "fdir" / f"{name.split('.')[1]}.py").exists():
                continue
            wrong.setdefault(path.name, []).append(name)
    assert wrong == {}
