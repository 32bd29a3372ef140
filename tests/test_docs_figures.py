"""The figures README.md and docs/ quote from bench/results/ agree with the JSON (bench/docs_figures.py)."""

from __future__ import annotations

import pytest

from bench import docs_figures


def test_every_quoted_figure_matches_bench_results():
    bad = docs_figures.problems()
    assert not bad, "\n".join(bad) + "\n(after a bench re-run: python -m bench.docs_figures --write)"


@pytest.mark.parametrize("figure", docs_figures.FIGURES, ids=lambda f: f"{f.doc}:{f.what}")
def test_the_check_fails_when_a_figure_drifts(figure, monkeypatch):
    """Each figure is really compared: a changed result makes the check fail."""
    wrong = docs_figures.Figure(figure.doc, figure.pattern, lambda: "9999.9", figure.what)
    monkeypatch.setattr(docs_figures, "FIGURES", [wrong])
    (problem,) = docs_figures.problems()
    assert "9999.9" in problem and figure.doc in problem
