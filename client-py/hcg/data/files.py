"""Files that survive a kill: atomic replacement (a temporary file, fsync, rename, fsync of
the folder), streamed SHA-256 digests, and JSONL whose torn last line (a kill mid-append) is
left out by readers and cut off before the next append."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

BLOCK_BYTES = 1 << 20


def fsync_dir(path: str | Path) -> None:
    """Makes a rename or a new file in folder ``path`` durable (no-op where folders cannot be
    opened, as on Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | Path, data: bytes | str) -> None:
    """``path`` holds ``data`` whole or its old contents, never a part: written beside it
    under ``NAME.tmp``, fsynced, renamed over it."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def sha256_file(path: str | Path) -> str:
    """The hex SHA-256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(BLOCK_BYTES):
            digest.update(block)
    return digest.hexdigest()


def complete_lines(path: str | Path) -> list[str]:
    """The lines of ``path`` that end in a newline (a torn last line is not one); none for a
    missing file."""
    path = Path(path)
    if not path.exists():
        return []
    data = path.read_bytes()
    return data[: data.rfind(b"\n") + 1].decode().splitlines()


def drop_torn_line(path: str | Path) -> None:
    """Cuts a last line without its newline off ``path``, so an append starts a fresh line."""
    path = Path(path)
    if not path.exists():
        return
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        with open(path, "r+b") as f:
            f.truncate(end)
            os.fsync(f.fileno())
