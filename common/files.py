"""Writing files so that a crash or a second writer never leaves a half-written one."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _read_umask() -> int:
    mask = os.umask(0o022)  # the only way to read it is to set it; done once, at import
    os.umask(mask)
    return mask


# mkstemp makes its file 0600; a file written here gets the mode open() would have given it.
_MODE = 0o666 & ~_read_umask()


def atomic_write(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data`` in one step: a reader sees the old file or the new one.

    The temporary file has a unique name in the same directory (so two writers of one path
    never write into each other's temporary file, and ``os.replace`` stays on one file system);
    it is fsynced before the rename, and the directory after it, so the new name survives a
    power cut. On any error the temporary file is removed and the error raised.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:
        directory = os.open(path.parent, os.O_RDONLY)
    except OSError:  # a directory that cannot be opened for reading: the rename is done anyway
        return
    try:
        os.fsync(directory)
    except OSError:
        pass
    finally:
        os.close(directory)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, text.encode())
