"""The import layering of docs/design.md: sims → contactqp → learning → crossval | tracking →
drc. No module imports a package above its own layer (crossval and tracking, one layer, do
not import each other), and importing `sims` loads no simulator and no torch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = {
    "sims": 0,
    "contactqp": 1,
    "learning": 2,
    "crossval": 3,
    "tracking": 3,
    "viz": 3,
    "drc": 4,
}
"""Package → layer; a package may import only its own and lower layers."""
HEAVY = ("mujoco", "pydrake", "warp", "newton", "torch")
"""Simulators and torch: imported only by the code that runs them."""


def imported_packages(path: Path) -> list[tuple[int, str, str]]:
    """(line, top-level package, statement) of every absolute import in a file, at any depth
    (inside functions, `if TYPE_CHECKING:` blocks and `try:` included)."""
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name.split(".")[0], ast.unparse(node)) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module.split(".")[0], ast.unparse(node)))
    return found


def layer_violations(package: str) -> list[str]:
    """'module:line: `import ...` (why)' for each import of `package`'s modules that reaches a
    higher layer or the other package of the same layer."""
    own = LAYERS[package]
    bad = []
    for path in sorted((REPO / package).rglob("*.py")):
        module = ".".join(path.relative_to(REPO).with_suffix("").parts)
        for line, target, statement in imported_packages(path):
            if target == package or target not in LAYERS:
                continue
            if LAYERS[target] >= own:
                where = "the same layer" if LAYERS[target] == own else "a higher layer"
                bad.append(f"{module}:{line}: `{statement}` imports {target}, {where}")
    return bad


@pytest.mark.parametrize("package", sorted(LAYERS))
def test_no_module_imports_a_higher_layer(package):
    bad = layer_violations(package)
    assert not bad, f"{package} (layer {LAYERS[package]}) must not import:\n" + "\n".join(bad)


def test_the_check_sees_imports_inside_functions(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import numpy\n\ndef f():\n    if True:\n        from drc.config import load\n")
    assert (5, "drc", "from drc.config import load") in imported_packages(src)


def test_importing_sims_loads_no_simulator_or_torch():
    code = (
        "import sys, sims, sims.config, sims.store, sims.scene, sims.frames, sims.jsonio; "
        f"print([m for m in {HEAVY!r} if m in sys.modules])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr
