"""Data flows one way (DESIGN.md): identification -> tuning -> assistant -> (MAVLink) -> sitl.

Every import statement of every module is checked against the allowed directions,
including imports inside functions.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("identification", "tuning", "assistant", "sitl")
ALLOWED = {
    "identification": set(),
    "tuning": {"identification.models", "identification.errors", "identification"},
    "assistant": {"identification", "tuning"},
    "sitl": set(),
}


def _project_imports(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for name in names:
            if name.split(".")[0] in PACKAGES + ("tests", "bench"):
                yield node.lineno, name


def _allowed(pkg: str, name: str) -> bool:
    top = name.split(".")[0]
    if top == pkg:
        return True
    rules = ALLOWED[pkg]
    if pkg == "tuning":  # model types only
        return name in rules or name.startswith(("identification.models", "identification.errors")) or name == "identification"
    return top in rules


@pytest.mark.parametrize("pkg", PACKAGES)
def test_import_directions(pkg):
    files = sorted((ROOT / pkg).rglob("*.py"))
    assert files, f"package {pkg} has no modules"
    bad = [
        f"{f.relative_to(ROOT)}:{line} imports {name}"
        for f in files
        for line, name in _project_imports(f)
        if not _allowed(pkg, name)
    ]
    assert not bad, "imports against the data flow of DESIGN.md:\n" + "\n".join(bad)


def test_tuning_takes_only_model_types_from_identification():
    # `from identification import X` must name model types/errors only.
    allowed = {"PlantModel", "IdentifiedAxis", "Structure", "ModelError", "IdentificationError"}
    bad = []
    for f in sorted((ROOT / "tuning").rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module == "identification":
                bad += [f"{f.name}: {a.name}" for a in node.names if a.name not in allowed]
    assert not bad, bad


def test_the_rule_catches_a_violation(tmp_path):
    # The checker itself must be able to fail.
    bad = tmp_path / "x.py"
    bad.write_text("import assistant.link\nfrom tuning import design\n")
    names = [n for _, n in _project_imports(bad)]
    assert names == ["assistant.link", "tuning"]
    assert not _allowed("sitl", "assistant.link")
    assert not _allowed("identification", "tuning")
    assert not _allowed("tuning", "identification.fit")
    assert _allowed("assistant", "tuning.design")
