"""All-or-nothing output folders that never destroy what needleplan did not write.

An output folder is written as a hidden staging folder beside it and swapped in when complete,
so a failed or interrupted run leaves the previous output as it was. Every folder needleplan
writes carries a marker file (:data:`MARKER_NAME`); an existing folder is replaced only if it is
empty or carries the marker, anything else is refused before any computation starts.

The swap is atomic where the system allows it (Linux ``renameat2(RENAME_EXCHANGE)``); elsewhere
the two renames run with SIGINT and SIGTERM held back (and handled right after). Staging and
backup folders carry the process id in their names: a later run removes those of processes that
no longer exist (and puts a backup back if a run was killed between the two renames).
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import itertools
import logging
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from needleplan.errors import OutputError
from needleplan.output.atomic import apply_umask

log = logging.getLogger(__name__)

#: Name of the marker file in every output folder needleplan writes.
MARKER_NAME = ".needleplan-output"
_MARKER_TEXT = (
    "This folder was written by needleplan. needleplan replaces it as a whole when it writes\n"
    "to it again; remove this file to protect the folder from that.\n"
)
_SHOWN = 5  # foreign entries named in a refusal


def _absolute(out_dir: str | os.PathLike[str]) -> Path:
    text = os.fspath(out_dir)
    if not str(text).strip():
        raise OutputError("the output folder name is empty")
    return Path(os.path.abspath(text))


def is_needleplan_output(path: str | os.PathLike[str]) -> bool:
    """True if ``path`` is a folder holding needleplan's marker file."""
    p = Path(path)
    return p.is_dir() and not p.is_symlink() and (p / MARKER_NAME).is_file()


def _is_within(inner: Path, outer: Path) -> bool:
    try:
        inner.relative_to(outer)
    except ValueError:
        return False
    return True


def check_output_directory(
    out_dir: str | os.PathLike[str], protect: Iterable[str | os.PathLike[str]] = ()
) -> Path:
    """Check that ``out_dir`` may be (re)placed by an output folder; return its absolute path.

    It may be missing, an empty folder or a folder that needleplan wrote (with the marker).

    Parameters
    ----------
    out_dir : path
    protect : paths that must survive (the scenario file, its mesh): refused if inside out_dir.

    Raises
    ------
    OutputError
        If it is a file, a symbolic link, the current folder or one above it, a folder holding
        files needleplan did not write, or if it contains a protected path.
    """
    target = _absolute(out_dir)
    if target.parent == target:
        raise OutputError(f"{target}: the root folder cannot be an output folder")
    if _is_within(Path.cwd(), target):
        raise OutputError(
            f"{target}: is the current folder or contains it; give a folder for the outputs"
        )
    for p in protect:
        if _is_within(Path(os.path.abspath(p)), target):
            raise OutputError(
                f"{target}: contains the input {p}, which writing the outputs there would delete"
            )
    if target.is_symlink():
        raise OutputError(f"{target}: is a symbolic link; give the folder itself")
    if not target.exists():
        return target
    if not target.is_dir():
        raise OutputError(f"{target}: exists and is not a folder")
    if (target / MARKER_NAME).is_file():
        return target
    try:
        entries = sorted(e.name for e in itertools.islice(os.scandir(target), _SHOWN + 1))
    except OSError as exc:
        raise OutputError(f"{target}: cannot read the folder ({exc.strerror})") from None
    if entries:
        shown = ", ".join(entries[:_SHOWN]) + (", ..." if len(entries) > _SHOWN else "")
        raise OutputError(
            f"{target}: the folder exists and holds files that needleplan did not write "
            f"({shown}); needleplan replaces only empty folders and its own output folders "
            f"(which hold {MARKER_NAME}). Choose another folder, or empty this one."
        )
    return target


# ------------------------------------------------------------------------ leftovers
def _pattern(name: str) -> re.Pattern[str]:
    return re.compile(rf"^\.{re.escape(name)}\.needleplan-(staging|old)-(\d+)-[A-Za-z0-9_]+$")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, but not ours to signal
        return True
    return True


def _ours_or_empty(path: Path) -> bool:
    if (path / MARKER_NAME).is_file():
        return True
    try:
        return next(os.scandir(path), None) is None
    except OSError:
        return False


def clean_leftovers(target: Path) -> list[Path]:
    """Remove staging and backup folders of killed runs beside ``target``; return them.

    Only folders named by this module, of processes that no longer exist, and holding the
    marker (or empty) are touched. If ``target`` is missing and a backup of it is left (a run
    was killed between moving the old folder aside and moving the new one in), the backup is
    put back.
    """
    parent = target.parent
    pattern = _pattern(target.name)
    removed: list[Path] = []
    try:
        entries = [e for e in os.scandir(parent) if pattern.match(e.name)]
    except OSError:
        return removed
    for entry in sorted(entries, key=lambda e: e.name):
        kind, pid = pattern.match(entry.name).groups()  # type: ignore[union-attr]
        path = Path(entry.path)
        if _alive(int(pid)) or path.is_symlink() or not path.is_dir():
            continue
        if not _ours_or_empty(path):
            continue
        if kind == "old" and not target.exists() and not target.is_symlink():
            with contextlib.suppress(OSError):
                os.replace(path, target)
                log.warning("restored %s from the backup of a killed run", target)
                continue
        shutil.rmtree(path, ignore_errors=True)
        log.info("removed %s, left over by a killed run", path)
        removed.append(path)
    return removed


# ------------------------------------------------------------------------ the swap
def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.EXDEV):
        return False
    raise OSError(code, os.strerror(code), str(b))


@contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back during the block; one that arrived is handled after it.

    The Python-level handlers are swapped for a recorder (a thread signal mask would not do:
    the kernel delivers a process signal to any thread that does not block it, such as a BLAS
    worker, and Python then runs the handler in the main thread all the same).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []

    def hold(signum: int, frame: object) -> None:
        pending.append(signum)

    old = {s: signal.signal(s, hold) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        if pending:
            s = pending[0]
            handler = old[s]
            if callable(handler):
                handler(s, None)
            elif handler != signal.SIG_IGN:
                signal.raise_signal(s)


class OutputStage:
    """A staging folder for ``target``, created (and the location checked) up front.

    Use :func:`staged_directory`; ``commit()`` swaps the stage in, ``discard()`` removes it.
    """

    def __init__(
        self, out_dir: str | os.PathLike[str], protect: Iterable[str | os.PathLike[str]] = ()
    ) -> None:
        self.protect = list(protect)
        self.target = check_output_directory(out_dir, self.protect)
        parent = self.target.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            blocker = None
            for a in [parent, *parent.parents]:
                if a.exists():
                    blocker = a
                    break
            if blocker is not None and not blocker.is_dir():
                raise OutputError(f"{self.target}: {blocker} is a file, not a folder") from None
            raise OutputError(
                f"{self.target}: cannot create the folder {parent} ({exc.strerror or exc})"
            ) from None
        clean_leftovers(self.target)
        prefix = f".{self.target.name}.needleplan-staging-{os.getpid()}-"
        try:
            self.path = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
        except OSError as exc:
            raise OutputError(
                f"{self.target}: cannot write in {parent} ({exc.strerror or exc})"
            ) from None
        try:
            (self.path / MARKER_NAME).write_text(_MARKER_TEXT, encoding="utf-8")
            apply_umask(self.path, directory=True)
        except OSError as exc:
            self.discard()
            raise OutputError(f"{self.target}: cannot write in {parent} ({exc.strerror})") from None

    def commit(self) -> Path:
        """Replace the target by the stage (atomically where possible); return the target."""
        target = check_output_directory(self.target, self.protect)  # may have changed meanwhile
        with _signals_held():
            if not target.exists():
                os.replace(self.path, target)
                return target
            if _exchange(self.path, target):
                old = self.path  # now holds the previous output
            else:
                old = Path(
                    tempfile.mkdtemp(
                        prefix=f".{target.name}.needleplan-old-{os.getpid()}-", dir=target.parent
                    )
                )
                os.rmdir(old)
                os.replace(target, old)
                try:
                    os.replace(self.path, target)
                except BaseException:
                    os.replace(old, target)
                    raise
        shutil.rmtree(old, ignore_errors=True)
        return target

    def discard(self) -> None:
        """Remove the staging folder (if still there)."""
        if self.path.exists() and not self.path.is_symlink():
            shutil.rmtree(self.path, ignore_errors=True)


@contextmanager
def staged_directory(
    out_dir: str | os.PathLike[str], *, protect: Iterable[str | os.PathLike[str]] = ()
) -> Iterator[Path]:
    """Yield a staging folder for ``out_dir``; on success it replaces ``out_dir`` whole.

    The location is checked and the staging folder created on entry, so open this before the
    computation: a location that cannot be used is refused before any work. If the block raises
    (or is interrupted), the staging folder is removed and ``out_dir`` is left as it was.
    ``out_dir`` must be missing, empty or a needleplan output folder (:data:`MARKER_NAME`);
    anything else raises :class:`~needleplan.errors.OutputError` and is left untouched.
    """
    stage = OutputStage(out_dir, protect)
    try:
        yield stage.path
        stage.commit()
    finally:
        stage.discard()
