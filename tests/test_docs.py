"""Every document the code or the docs cite exists in the repository, and none lies outside it.

A citation is a Markdown link ``[text](path)`` in a ``.md`` file, or a repository path
of a document (``docs/x.md``, ``bench/README.md``, ``README.md``...) named in code or docs.
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_SKIP_DIRS = {".venv", ".git", "__pycache__", "node_modules", ".pytest_cache"}
_MD_LINK = re.compile(r"\[[^\]]*\]\(([^)#\s]+)(?:#[^)]*)?\)")
_DOC_PATH = re.compile(r"(?<![\w./-])((?:\.\./|[\w-]+/)*[\w.-]+\.md)\b")


def _files(*suffixes: str) -> list[Path]:
    return sorted(p for p in ROOT.rglob("*") if p.suffix in suffixes and p.is_file()
                  and not _SKIP_DIRS.intersection(p.relative_to(ROOT).parts) and p != Path(__file__).resolve())


def _citations(path: Path, root: Path = ROOT) -> list[tuple[int, str, Path]]:
    """(line, cited text, resolved path) of every document ``path`` cites."""
    out = []
    for n, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if path.suffix == ".md":
            for target in _MD_LINK.findall(line):
                if not re.match(r"^[a-z]+://", target) and not target.startswith("mailto:"):
                    out.append((n, target, (path.parent / target).resolve()))
        for doc in _DOC_PATH.findall(line):
            if "://" in line and doc in line.split("://", 1)[1]:
                continue  # part of a web address
            # A bare name is relative to the citing file's folder or to the repository root.
            candidates = [(path.parent / doc).resolve(), (root / doc).resolve()]
            found = next((c for c in candidates if c.exists()), candidates[-1])
            out.append((n, doc, found))
    return out


def _problems(files: list[Path], root: Path = ROOT) -> list[str]:
    bad = []
    for f in files:
        for n, cited, resolved in _citations(f, root):
            where = f"{f.relative_to(root)}:{n}"
            if root not in resolved.parents and resolved != root:
                bad.append(f"{where} cites {cited}, outside the repository")
            elif not resolved.exists():
                bad.append(f"{where} cites {cited}, which does not exist")
    return bad


@pytest.mark.parametrize("kind", [".md", ".py"])
def test_every_cited_document_exists(kind):
    files = _files(kind)
    assert files, f"no {kind} files found"
    bad = _problems(files)
    assert not bad, "\n".join(bad)


def test_the_check_can_fail(tmp_path):
    # A repository of its own in tmp_path: the check never writes into the real docs/.
    root = tmp_path / "repo"
    (root / "docs").mkdir(parents=True)
    (root / "docs" / "architecture.md").write_text("# architecture\n", encoding="utf-8")
    doc = root / "docs" / "probe.md"
    doc.write_text("see [gone](nowhere.md) and ../shared/DESIGN.md and docs/architecture.md and [out](../../out.md)\n",
                   encoding="utf-8")
    bad = _problems([doc], root)
    assert any("nowhere.md" in b and "does not exist" in b for b in bad), bad
    assert any("DESIGN.md" in b for b in bad), bad
    assert any("out.md" in b and "outside the repository" in b for b in bad), bad
    assert not any("architecture.md" in b for b in bad), bad
