"""Atomic file writes: write to a temporary file beside the target, then rename."""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import secrets
import shutil
from pathlib import Path
from typing import Callable

__all__ = ["atomic_path", "atomic_write", "exclusive", "make_folder", "staged_outputs", "temp_name"]


def make_folder(path) -> list[Path]:
    """Make the folder ``path`` and its parents; returns the folders made, innermost first.

    A file where a folder must go is named as such (``mkdir`` says only "File exists").
    """
    path = Path(path)
    made, p = [], path
    while not p.exists() and not p.is_symlink() and p != p.parent:
        made.append(p)
        p = p.parent
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError) as exc:
        blocker = next((q for q in (path, *path.parents) if (q.exists() or q.is_symlink()) and not q.is_dir()), None)
        if blocker is None:
            raise
        what = "is a link to nothing" if blocker.is_symlink() and not blocker.exists() else "exists and is not a folder"
        wanted = "" if blocker == path else f" (wanted the folder {path})"
        raise NotADirectoryError(f"{blocker} {what}{wanted}") from exc
    return made


def _new_file_mode(path: Path) -> int:
    """The mode of the file being replaced, else ``0o666`` less the umask."""
    try:
        return path.stat().st_mode & 0o7777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


def temp_prefix(name: str) -> str:
    """Prefix of the temporary files of target ``name``: the whole name where it is short, else its start and a hash.

    Short enough that the temporary name fits where a 255-byte target name
    does, and never shared by two targets (a cleanup may glob for it).
    """
    if len(name) <= 64:
        return f".{name}."
    return f".{name[:40]}-{hashlib.sha256(name.encode()).hexdigest()[:16]}."


def temp_name(folder: Path, prefix: str, suffix: str = "") -> Path:
    """A fresh temporary name in ``folder``, not yet made.

    The caller makes it (``O_EXCL`` open, ``mkdir``) inside the ``try`` that
    removes it, so that no interrupt falls between making it and knowing it.
    """
    return Path(folder) / f"{prefix}{secrets.token_hex(8)}{suffix}"


@contextlib.contextmanager
def atomic_path(path):
    """The path of a temporary file next to ``path``; on success it is renamed onto ``path``.

    The file gets the mode a plain open would give. On any exception it is
    removed and ``path`` is untouched. For writers that need a path (memory
    maps); :func:`atomic_write` gives an open file.
    """
    path = Path(path)
    # The name is drawn before the file is made, so an interrupt at any point after (even inside the open) can
    # still remove it; mkstemp only returns the name after some Python code, where Ctrl-C leaves the file behind.
    tmp = temp_name(path.parent, temp_prefix(path.name), ".tmp")
    fd = None
    try:
        try:
            make_folder(path.parent)
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o600)
        except FileExistsError as exc:  # another writer's file (64 random bits): not ours to remove
            tmp = None
            raise _naming(exc, path) from exc
        except NotADirectoryError as exc:
            if exc.errno is None:  # make_folder's own message, which names the file in the way
                raise NotADirectoryError(f"cannot write {path}: {exc}") from exc
            raise _naming(exc, path) from exc
        except OSError as exc:
            raise _naming(exc, path) from exc
        if hasattr(os, "fchmod"):  # (not on Windows before Python 3.13)
            os.fchmod(fd, _new_file_mode(path))  # made 0600; give the mode a plain open would
        os.close(fd)
        fd = None
        yield tmp
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise _naming(exc, path) from exc
    except BaseException:
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)
        if tmp is not None:
            with contextlib.suppress(OSError):  # (never made, or its folder is not there: the first error is raised)
                os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb"):
    """Open a temporary file next to ``path``; on success rename it onto ``path``.

    On any exception the temporary file is removed and ``path`` is untouched.
    """
    with atomic_path(path) as tmp, open(tmp, mode) as f:
        yield f
        f.flush()
        os.fsync(f.fileno())


def _naming(exc: OSError, path: Path) -> OSError:
    """``exc`` as the same kind of error about ``path`` (not the temporary file beside it), its errno kept."""
    named = type(exc)(f"cannot write {path}: {exc.strerror or exc}")
    named.errno = exc.errno  # (a strerror or filename set here would replace the message in str())
    return named


@contextlib.contextmanager
def staged_outputs(out: Path, owned: Callable[[str], bool]):
    """Write a run's outputs into a staging folder inside ``out``; on success move them into place.

    Yields the staging folder. Entries of ``out`` that ``owned(name)`` claims
    (outputs of an earlier run) and that this run did not write are removed,
    so the folder holds one run's outputs. A failure while the outputs are
    written leaves ``out`` as it was (folders it made are removed again while
    empty); the move itself goes entry by entry (each one atomic), so a kill
    during it can leave a mix.
    """
    out = Path(out)
    made = make_folder(out)
    remove_stale_stages(out)
    stage = temp_name(out, f".stage-{os.getpid()}-")
    try:
        stage.mkdir()
        yield stage
        written = {item.name for item in stage.iterdir()}
        for item in sorted(stage.iterdir()):  # nothing of the user's is replaced by a thing of another kind
            check_replaceable(out / item.name, item.is_dir())
        for old in sorted(out.iterdir()):
            if old != stage and owned(old.name) and old.name not in written:
                _set_aside(old, stage)
        for item in sorted(stage.iterdir()):
            if item.name in written:
                target = out / item.name
                if target.is_dir() and not target.is_symlink():
                    _set_aside(target, stage)
                os.replace(item, target)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        for folder in made:  # what this run made and left empty
            try:
                folder.rmdir()
            except OSError:
                break
        raise
    finally:
        shutil.rmtree(stage, ignore_errors=True)


_STAGE = re.compile(r"^\.stage-(?:(\d+)-)?[0-9a-f]{16}$")


def _alive(pid: int) -> bool:
    if os.name == "nt":  # signal 0 is no liveness probe there: keep the folder
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OverflowError, OSError):
        return True  # another user's process (PermissionError) or unknowable: leave its folder
    return True


def remove_stale_stages(out: Path) -> None:
    """Remove staging folders in ``out`` that a killed run left: its process is gone (older, unnamed ones too)."""
    for entry in Path(out).iterdir():
        m = _STAGE.match(entry.name)
        if m and entry.is_dir() and not entry.is_symlink() and (m.group(1) is None or not _alive(int(m.group(1)))):
            shutil.rmtree(entry, ignore_errors=True)


def check_replaceable(target: Path, folder: bool) -> None:
    """Refuse (``FileExistsError`` naming it) a ``target`` that is a folder where a file goes, or the reverse.

    A run replaces its own outputs; a folder standing where it writes a file
    (or a file where it writes a folder) is not one of them.
    """
    if not (target.exists() or target.is_symlink()):
        return
    is_folder = target.is_dir() and not target.is_symlink()
    if is_folder != folder:
        there, goes = ("a folder", "file") if is_folder else ("a file", "folder")
        raise FileExistsError(f"{target} is {there} where this command writes its {target.name} {goes}; "
                              "move it away (nothing is removed that this command did not write)")


def _set_aside(entry: Path, stage: Path) -> None:
    """Remove ``entry``: a folder is moved into ``stage`` (removed with it), a file unlinked."""
    if entry.is_dir() and not entry.is_symlink():
        entry.rename(stage / f".old-{entry.name}")
    else:
        entry.unlink()


@contextlib.contextmanager
def exclusive(lock: Path, what: str):
    """Hold the advisory lock file ``lock`` for the block: a second process gets a ``RuntimeError`` naming it.

    For outputs that one process at a time may write (a resumable matrix, a
    checkpoint folder). Where ``fcntl`` is missing (Windows) nothing is locked.
    """
    try:
        import fcntl
    except ImportError:
        yield
        return
    lock = Path(lock)
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RuntimeError(f"{lock}: {what} is being written by another process (one writer at a time)") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
