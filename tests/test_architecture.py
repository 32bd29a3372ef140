"""Data flows one way (docs/architecture.md): identification -> tuning -> assistant -> (MAVLink) -> sitl.

Every import statement of every module is checked against the allowed directions,
including imports inside functions. ``contract`` is the one module both ends of the
MAVLink link may import; it imports nothing of ours and nothing outside the standard
library. ``cli`` is the user's entry point and may import everything but ``sitl``
(the simulator is started as a process). ``testkit`` is what the tests and the benchmarks
share: it may import every package, and no package may import it (nor ``tests`` or ``bench``).
``bench`` and ``testkit`` never import the tests, and nothing edits ``sys.path``: the bench
scripts run as modules from the repository root (``python -m bench.quality``) and pytest adds
the root (``pythonpath`` in pyproject.toml).
"""

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("contract", "identification", "tuning", "assistant", "cli", "sitl", "testkit")
ALLOWED = {
    "contract": set(),
    "identification": {"contract"},
    "tuning": {"identification.models", "identification.exceptions", "identification"},
    "assistant": {"contract", "identification", "tuning"},
    "cli": {"contract", "identification", "tuning", "assistant"},
    "sitl": {"contract"},
    "testkit": {"contract", "identification", "tuning", "assistant", "cli", "sitl"},
}


def _imports(path: Path):
    """(line, module, level) of every import in ``path``; ``level`` > 0 for relative imports."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, 0
        elif isinstance(node, ast.ImportFrom):
            yield node.lineno, node.module or "", node.level


def _project_imports(path: Path):
    for line, name, level in _imports(path):
        if level == 0 and name.split(".")[0] in PACKAGES + ("tests", "bench"):
            yield line, name


def _allowed(pkg: str, name: str) -> bool:
    top = name.split(".")[0]
    if top == pkg:
        return True
    rules = ALLOWED[pkg]
    if pkg == "tuning":  # model types only
        return name in rules or name.startswith(("identification.models", "identification.exceptions")) or name == "identification"
    return top in rules


def _modules(pkg: str) -> list[Path]:
    return sorted(p for p in (ROOT / pkg).rglob("*.py") if ".venv" not in p.parts)


@pytest.mark.parametrize("pkg", PACKAGES)
def test_import_directions(pkg):
    files = _modules(pkg)
    assert files, f"package {pkg} has no modules"
    bad = [
        f"{f.relative_to(ROOT)}:{line} imports {name}"
        for f in files
        for line, name in _project_imports(f)
        if not _allowed(pkg, name)
    ]
    assert not bad, "imports against the data flow of docs/architecture.md:\n" + "\n".join(bad)


def test_contract_is_standard_library_only():
    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    bad = [f"{f.relative_to(ROOT)}:{line} imports {name}" for f in _modules("contract")
           for line, name, level in _imports(f)
           if level == 0 and name.split(".")[0] not in stdlib | {"contract"}]
    assert not bad, "contract/ must import only the standard library:\n" + "\n".join(bad)


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _import_graph(pkg: str) -> dict[str, set[str]]:
    """Module -> the modules of the same package it imports at module level or in functions."""
    files = {(_module_name(f)): f for f in _modules(pkg)}
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, f in files.items():
        for _line, name, level in _imports(f):
            if level:
                continue
            # `from pkg.a import b` may name module pkg.a.b or attribute b of pkg.a: take the longest module.
            target = next((c for c in (name,) if c in files), None)
            if target and target != mod and not target == pkg:
                graph[mod].add(target)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


@pytest.mark.parametrize("pkg", PACKAGES)
def test_no_import_cycle_inside_a_package(pkg):
    cycle = _cycle(_import_graph(pkg))
    assert cycle is None, f"import cycle in {pkg}: {' -> '.join(cycle)}"


def test_no_two_packages_share_a_module_name():
    """Except the vehicle packages' own modules: every vehicle has the same shape (profile.py, vehicle.py,
    ...), always imported by its qualified name (``assistant.vehicles.<name>.profile``)."""
    seen: dict[str, list[str]] = {}
    vehicles = ROOT / "assistant" / "vehicles"
    for pkg in PACKAGES:
        for f in _modules(pkg):
            if f.parent.parent == vehicles:
                continue
            if f.name not in ("__init__.py", "__main__.py"):
                seen.setdefault(f.stem, []).append(str(f.relative_to(ROOT)))
    clashes = {name: paths for name, paths in seen.items() if len(paths) > 1}
    assert not clashes, f"module names used in more than one place: {clashes}"


def test_tuning_takes_only_model_types_from_identification():
    # `from identification import X` must name model types/errors only.
    allowed = {"PlantModel", "IdentifiedAxis", "Structure", "ModelError", "IdentificationError"}
    bad = []
    for f in _modules("tuning"):
        for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module == "identification":
                bad += [f"{f.name}: {a.name}" for a in node.names if a.name not in allowed]
    assert not bad, bad


def _files(*dirs: str) -> list[Path]:
    return sorted(p for d in dirs for p in (ROOT / d).rglob("*.py") if ".venv" not in p.parts)


TEST_MODULES = {p.stem for p in (ROOT / "tests").glob("*.py")}


def _test_imports(path: Path):
    """(line, module) of every import of ``tests`` or of a module living in tests/."""
    for line, name, level in _imports(path):
        if level == 0 and (name.split(".")[0] == "tests" or name.split(".")[0] in TEST_MODULES):
            yield line, name


def _sys_path_uses(path: Path):
    """Lines that touch ``sys.path``."""
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Attribute) and node.attr == "path" and isinstance(node.value, ast.Name) and node.value.id == "sys":
            yield node.lineno


def test_bench_and_testkit_never_import_the_tests():
    bad = [f"{f.relative_to(ROOT)}:{line} imports {name}" for f in _files("bench", "testkit") for line, name in _test_imports(f)]
    assert not bad, "bench/ and testkit/ must not import tests/ (shared helpers belong in testkit/):\n" + "\n".join(bad)


def test_nothing_edits_sys_path():
    files = _files(*PACKAGES, "tests", "bench")
    assert any(f.parent.name == "bench" for f in files)
    bad = [f"{f.relative_to(ROOT)}:{line}" for f in files for line in _sys_path_uses(f)]
    assert not bad, "sys.path edited (run bench scripts as python -m bench.<script>):\n" + "\n".join(bad)


def test_the_rules_catch_violations(tmp_path):
    # The checkers themselves must be able to fail.
    bad = tmp_path / "x.py"
    bad.write_text("import assistant.link\nfrom tuning import design\nfrom . import y\n")
    names = [n for _, n in _project_imports(bad)]
    assert names == ["assistant.link", "tuning"]
    assert not _allowed("sitl", "assistant.link")
    assert not _allowed("identification", "tuning")
    assert not _allowed("tuning", "identification.fit")
    assert not _allowed("contract", "assistant")
    assert not _allowed("sitl", "identification")
    assert _allowed("assistant", "tuning.design")
    assert _allowed("sitl", "contract.axes")
    assert not _allowed("assistant", "testkit.faultproxy")
    assert not _allowed("testkit", "tests.test_ident_fit")
    assert not _allowed("testkit", "bench._common")
    assert _allowed("testkit", "sitl.process")
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    script = tmp_path / "bench_x.py"
    script.write_text("import sys\nsys.path.insert(0, 'tests')\nfrom test_ident_fit import x\nimport tests.faults\nimport testkit\n")
    assert list(_sys_path_uses(script)) == [2]
    assert [n for _, n in _test_imports(script)] == ["test_ident_fit", "tests.faults"]


def _vehicle_names() -> set[str]:
    from assistant.vehicles import PACKAGES as VEHICLES, PROFILES

    return set(VEHICLES) | set(PROFILES)


def _front_door() -> list[Path]:
    """The modules that must work for every vehicle alike: the CLI and the session state machine."""
    return _modules("cli") + [ROOT / "assistant" / "session.py", ROOT / "assistant" / "pipeline.py"]


def _names_a_vehicle(path: Path) -> list[str]:
    """Where ``path`` imports a vehicle package or names a vehicle in its code (docstrings and prose aside)."""
    names = _vehicle_names()
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    bad = []
    for node in ast.walk(tree):
        modules = ([node.module] if isinstance(node, ast.ImportFrom) and node.module else
                   [a.name for a in node.names] if isinstance(node, ast.Import) else [])
        for module in modules:
            parts = module.split(".")
            if parts[:2] == ["assistant", "vehicles"] and len(parts) > 2 and parts[2] in names:
                bad.append(f"line {node.lineno}: imports {module}")
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value.lower() in names:
            bad.append(f"line {node.lineno}: the vehicle name {node.value!r}")
        elif isinstance(node, (ast.Name, ast.Attribute)):
            ident = (node.id if isinstance(node, ast.Name) else node.attr).lower()
            if any(n in ident for n in names if n != "hover") or ident.startswith("hover"):
                bad.append(f"line {node.lineno}: {ident}")
    return bad


@pytest.mark.parametrize("path", _front_door(), ids=lambda p: str(p.relative_to(ROOT)))
def test_cli_and_session_name_no_vehicle(path):
    """The vehicle comes from its profile (``assistant.vehicles``): the CLI and the session import no vehicle
    package and compare nothing with a vehicle's name (docs/architecture.md, "Adding a vehicle")."""
    bad = _names_a_vehicle(path)
    assert not bad, f"{path.relative_to(ROOT)} names a vehicle: " + "; ".join(bad)


def test_the_vehicle_name_check_finds_a_vehicle_name(tmp_path):
    """The check above fails on code that picks a vehicle by name (so it can fail)."""
    src = tmp_path / "probe.py"
    src.write_text("from assistant.vehicles.arducopter.vehicle import ArduCopterVehicle\n"
                   "if profile.name == 'arducopter':\n    vehicle = ArduCopterVehicle()\n")
    assert len(_names_a_vehicle(src)) == 3
