"""The firmware peers the tests fly: found once per process, or the reason a test skips."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest


def find_peer(find: Callable[[], Path], not_found: type[Exception]) -> tuple[Path | None, str]:
    """``(path, "")`` of the peer ``find`` locates, or ``(None, why)`` when it raises ``not_found``."""
    try:
        return find(), ""
    except not_found as exc:
        return None, str(exc)


def requires(peer: Path | None, missing: str) -> pytest.MarkDecorator:
    """A skip marker for tests that fly ``peer``, with the finder's reason when it is absent."""
    return pytest.mark.skipif(peer is None, reason=missing or "-")
