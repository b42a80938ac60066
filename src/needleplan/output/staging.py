"""All-or-nothing output directories: write into a hidden staging folder, then swap it in."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def check_output_directory(out_dir: str | os.PathLike[str]) -> Path:
    """Raise NotADirectoryError early if ``out_dir`` exists and is not a directory."""
    target = Path(out_dir)
    if target.exists() and not target.is_dir():
        raise NotADirectoryError(f"--out {target}: exists and is not a directory")
    return target


@contextmanager
def staged_directory(out_dir: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary folder beside ``out_dir``; on success it replaces ``out_dir`` whole.

    If the block raises, the staging folder is removed and ``out_dir`` is left as it was, so a
    failed run leaves no half-written output. A previous ``out_dir`` is replaced as a whole, so
    no stale file of an earlier run survives next to the new ones.
    """
    target = check_output_directory(out_dir)
    parent = target.parent if str(target.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.staging-", dir=parent))
    try:
        yield stage
        backup = None
        if target.exists():
            backup = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=parent))
            os.rmdir(backup)
            os.replace(target, backup)
        try:
            os.replace(stage, target)
        except BaseException:
            if backup is not None:
                os.replace(backup, target)
            raise
        if backup is not None:
            shutil.rmtree(backup, ignore_errors=True)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
