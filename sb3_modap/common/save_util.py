"""Atomic writes: a file or folder is written beside its target and swapped in, so a failed write loses nothing."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_directory", "atomic_path", "writable_error"]


def writable_error(path: str | os.PathLike, exc: OSError, what: str = "") -> OSError:
    """
    The same kind of ``OSError`` (``PermissionError``, ``FileNotFoundError``, ...) with a message that names ``path``.

    :param path: the file or folder that could not be written
    :param exc: the error raised by the write
    :param what: what was being written (``"the dynamics ensemble"``), for the message
    :return: the error to raise (``from exc``)
    """
    reason = exc.strerror or str(exc)
    message = f"Could not write {what + ' to ' if what else ''}{os.fspath(path)}: {reason}"
    if exc.errno is None:
        return OSError(message)
    # OSError(errno, ...) builds the matching subclass (PermissionError for EACCES, ...)
    return OSError(exc.errno, message, os.fspath(path))


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, what: str = "") -> Iterator[Path]:
    """
    Write a file atomically: yield a temporary path beside ``path``; on success it replaces ``path`` (``os.replace``),
    on any error it is removed and ``path`` is left as it was.

    :param path: the file to write
    :param what: what is written, for error messages
    :return: the temporary path to write to
    """
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        # hidden, same folder (so the same file system: os.replace is atomic), never a name a reader looks for
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    except OSError as exc:
        raise writable_error(target, exc, what) from exc
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp makes the file private (0600): give it the mode an ordinary write would (0666 less the umask)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, what: str = "") -> Iterator[Path]:
    """
    Write a folder atomically: yield an empty hidden staging folder beside ``path``; on success it takes the place
    of ``path`` (an existing ``path`` is moved aside first and deleted only once the new one is in place), on any
    error it is deleted and ``path`` is left as it was.

    :param path: the folder to write
    :param what: what is written, for error messages
    :return: the staging folder to fill
    """
    target = Path(path)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".staging", dir=target.parent))
    except OSError as exc:
        raise writable_error(target, exc, what) from exc
    try:
        yield staging
        old = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.old") if target.exists() else None
        if old is not None:
            os.rename(target, old)
        try:
            os.rename(staging, target)
        except BaseException:
            if old is not None:
                os.rename(old, target)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
