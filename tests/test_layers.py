"""Who may import whom, read from the source (every import statement, lazy ones included)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("detector", "calibrators", "evaluation", "training", "reproduce", "service", "calidet")
# package -> the packages (or modules) of ours it may import; the CLI (calidet) may reach every one
ALLOWED = {
    "detector": {"detector"},
    "calibrators": {"calibrators", "detector"},
    "evaluation": {"evaluation", "detector", "calibrators"},
    "training": {"training", "detector", "calibrators", "evaluation"},
    "service": {"service", "detector", "calibrators"},
    # the paper's experiments drive the real service only through its client modules
    "reproduce": {
        "reproduce",
        "detector",
        "calibrators",
        "evaluation",
        "training",
        "service.launch",
        "service.loadgen",
    },
}
TORCH_FREE = ("detector", "calibrators", "evaluation", "service")


def _imports(path: Path, package: str) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    mod_parts = path.relative_to(ROOT).with_suffix("").parts
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = list(mod_parts[: len(mod_parts) - node.level])
                name = ".".join([*base, node.module] if node.module else base)
                out |= {name} if node.module else {f"{name}.{a.name}" for a in node.names}
            else:
                out.add(node.module or "")
    return out


def _edges():
    for package in ALLOWED:
        for path in sorted((ROOT / package).rglob("*.py")):
            for name in _imports(path, package):
                yield package, path.relative_to(ROOT), name


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_each_package_imports_only_the_layers_below_it(package):
    bad = []
    for pkg, path, name in _edges():
        if pkg != package or name.split(".")[0] not in OURS:
            continue
        allowed = ALLOWED[package]
        if not any(name == a or name.startswith(a + ".") for a in allowed):
            bad.append(f"{path}: {name}")
    assert bad == [], "\n".join(bad)


@pytest.mark.parametrize("package", TORCH_FREE)
def test_torch_free_packages_never_import_torch(package):
    bad = [
        f"{path}: {name}" for pkg, path, name in _edges() if pkg == package and name.split(".")[0] == "torch"
    ]
    assert bad == [], "\n".join(bad)
