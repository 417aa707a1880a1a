"""MAVLink 2 signing keys from a key file.

A key is 32 bytes. The file holds either
- exactly 32 raw bytes, or
- 64 hexadecimal characters (whitespace around them is ignored), or
- a passphrase (one line of text): the key is SHA-256 of it, as MAVProxy's
  ``signing setup PASSPHRASE`` derives it, so both ends can share one phrase.

The key itself is never put in an exception message or a log line; errors name the
file and what is wrong with its shape only.
"""
from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

from ..readfile import read_bytes

KEY_BYTES = 32


class KeyFileError(ValueError):
    """The key file is missing or unusable; the message names the file, never the key."""


def load_key(path: str | os.PathLike) -> bytes:
    p = Path(path)
    data = read_bytes(p, KeyFileError, missing="signing key file not found",
                      directory="is a directory, not a signing key file", what="the signing key file")
    if len(data) == KEY_BYTES:
        return data
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise KeyFileError(f"{p}: expected 32 raw bytes, 64 hex characters or a passphrase; "
                           f"got {len(data)} bytes of binary") from None
    if not text:
        raise KeyFileError(f"{p}: the signing key file is empty")
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass  # 64 characters that are not hex: a passphrase
    if "\n" in text:
        raise KeyFileError(f"{p}: a passphrase key file must hold one line, got {text.count(chr(10)) + 1} lines")
    return hashlib.sha256(text.encode("utf-8")).digest()


def readable_by_others(path: str | os.PathLike) -> bool:
    """True when group or others may read the key file (worth a warning)."""
    try:
        return bool(os.stat(path).st_mode & (stat.S_IRGRP | stat.S_IROTH))
    except OSError:
        return False
