"""MAVLink 2 signing: the key-file format and the timestamp base, shared by both ends."""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

# Signing timestamps count 10 us since 2015-01-01 00:00 UTC (MAVLink 2 signing spec).
SIGNING_EPOCH_S = 1420070400


def signing_timestamp(now_s: float | None = None) -> int:
    """MAVLink signing timestamp (units of 10 us since 2015) of Unix time ``now_s`` (default: now).

    The spec ties it to the wall clock (it must keep increasing across restarts),
    so this is the one place ``time.time()`` is right.
    """
    now = time.time() if now_s is None else float(now_s)
    return int((now - SIGNING_EPOCH_S) * 100_000)


def read_signing_key(path: str | Path) -> bytes:
    """Read a MAVLink 2 signing key file.

    Parameters
    ----------
    path : str or Path
        A file holding the 32 raw key bytes, 64 hex digits, or a passphrase
        (hashed with SHA-256, as MAVProxy's ``signing setup`` does).

    Returns
    -------
    bytes
        The 32-byte secret key.

    Raises
    ------
    ValueError
        The file cannot be read, is empty, or is not text and not 32 bytes.
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read signing key file {path}: {exc.strerror}") from None
    if len(raw) == 32:
        return raw
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise ValueError(f"signing key file {path}: expected 32 raw bytes, 64 hex digits or a passphrase, "
                         f"got {len(raw)} bytes of binary data") from None
    if not text:
        raise ValueError(f"signing key file {path} is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass  # not hex: a 64-character passphrase
    return hashlib.sha256(text.encode("utf-8")).digest()
