"""Durable file writes, shared by every room that writes what a user must not lose
(checkpoints, reports, keys, audit checkpoints, exported policies).

``atomic_write``: readers see either the old file or all of the new one, even after a crash —
the data goes to a temporary file created with its final permissions (never briefly
world-readable), is fsynced, renamed over the target, and the folder is fsynced so the new name
survives too. ``write_new_private`` does the same for a secret that must never replace an
existing file.
"""

from __future__ import annotations

import os
from pathlib import Path


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_temp(path: Path, data: bytes, mode: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)  # the umask can only remove bits; make the mode exact
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        tmp.unlink(missing_ok=True)
        raise
    os.close(fd)
    return tmp


def atomic_write(path: str | Path, data: bytes, *, mode: int = 0o644) -> None:
    path = Path(path)
    tmp = _write_temp(path, data, mode)
    try:
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_new_private(path: str | Path, data: bytes) -> bool:
    """Write a secret with mode 0600, atomically, only if ``path`` does not exist yet; return
    False (writing nothing) when it does."""
    path = Path(path)
    if path.exists():
        return False
    tmp = _write_temp(path, data, 0o600)
    try:
        os.link(tmp, path)  # unlike rename, fails if the target appeared meanwhile
    except FileExistsError:
        return False
    finally:
        os.unlink(tmp)
    fsync_dir(path.parent)
    return True


def unwritable_folder_reason(folder: str | Path) -> str | None:
    """Why files could not be written into ``folder`` (which may not exist yet), or None when
    they could: checked up front, creating nothing, so a command can refuse a bad output folder
    before it does any work and leave nothing behind."""
    folder = Path(folder)
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        return "exists and is not a folder" if probe == folder else f"cannot create the folder: {probe} is not a folder"
    if not os.access(probe, os.W_OK | os.X_OK):
        return "the folder is not writable" if probe == folder else f"cannot create the folder: {probe} is not writable"
    return None


def unwritable_file_reason(path: str | Path) -> str | None:
    """Why a new file could not be written at ``path`` (its folders are created as needed, as
    ``atomic_write`` does), or None when it could; checked up front like the folder case."""
    path = Path(path)
    if path.is_dir():
        return "is a folder"
    return unwritable_folder_reason(path.parent if str(path.parent) else Path("."))
