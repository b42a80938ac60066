"""Atomic file writes: write a temporary file beside the target, then ``os.replace`` it."""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

logger = logging.getLogger(__name__)


def current_umask() -> int:
    """The process's file-mode creation mask (read without changing it for long)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def apply_umask(path: Path, *, directory: bool = False) -> None:
    """Give ``path`` the permissions a plain ``open``/``mkdir`` would: 0o666 (0o777) & ~umask.

    ``tempfile`` creates files 0600 and folders 0700 whatever the umask; outputs should be
    readable like any other file the user writes.
    """
    base = 0o777 if directory else 0o666
    try:
        os.chmod(path, base & ~current_umask())
    except OSError as exc:  # pragma: no cover - depends on the file system
        logger.warning("could not set the permissions of %s: %s", path, exc)


def temporary_path_beside(target: Path) -> Path:
    """Create (and close) an empty temporary file beside ``target`` and return its path."""
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    return Path(name)


def remove_quietly(path: Path) -> None:
    """Delete a file if it exists; log (do not raise) other failures."""
    try:
        path.unlink()
    except FileNotFoundError:
        pass
    except OSError as exc:  # pragma: no cover - depends on the file system
        logger.warning("could not remove temporary file %s: %s", path, exc)


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, else vanishes.

    Parent directories are created. A failure inside the block leaves ``path`` untouched.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path_beside(target)
    try:
        yield tmp
        apply_umask(tmp)
        os.replace(tmp, target)
    except BaseException:
        remove_quietly(tmp)
        raise
