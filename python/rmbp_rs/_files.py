"""Reading and writing files the way every command does, with no NumPy (so that `rmbp filter`
need not import it): UTF-8 text with errors that name the argument, and atomic writes that never
replace the user's inputs and give the new file the usual permissions.

`os.path`, not `pathlib`: pathlib's import (with `urllib.parse` and `ipaddress`) took about 4 ms,
a twentieth of `rmbp filter`'s start-up."""

from __future__ import annotations

import os
import time

from rmbp_rs._core import InvalidInputError

__all__ = ["publish_mode", "read_text", "write_atomically"]


def read_text(path: str | os.PathLike[str], what: str) -> str:
    """The UTF-8 text of `path`; a missing or unreadable file is an `InvalidInputError` naming
    `what` (the argument) and the path."""
    name = os.fspath(path)
    try:
        with open(name, encoding="utf-8") as stream:
            return stream.read()
    except FileNotFoundError:
        raise InvalidInputError(f"{what}: no such file {name!r}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{what}: cannot read {name!r} ({exc})") from None


def publish_mode(path: str | os.PathLike[str]) -> None:
    """Gives a file made by `tempfile.mkstemp` (always 0600) the permissions any newly created
    file gets, 0666 less the process umask, before it is renamed into place."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def write_atomically(
    path: str | os.PathLike[str], text: str, *, protect: tuple[str | os.PathLike[str], ...] = ()
) -> None:
    """Writes `text` to `path` through a temporary file and a rename, so a reader never sees half a
    file; refuses to replace any path in `protect` (the user's inputs)."""
    name = os.fspath(path)
    target = os.path.realpath(name)
    for guarded in protect:
        if os.path.exists(guarded) and os.path.exists(target) and os.path.samefile(guarded, target):
            raise InvalidInputError(f"output: {name!r} is an input file; refusing to overwrite it")
    directory = os.path.dirname(target)
    if not os.path.isdir(directory):
        raise InvalidInputError(f"output: directory {directory!r} does not exist")
    handle, temporary = _create_beside(target)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(text)
        os.replace(temporary, target)
    except BaseException:
        try:
            os.unlink(temporary)
        except FileNotFoundError:
            pass
        raise


def _create_beside(target: str) -> tuple[int, str]:
    """A new temporary file next to `target` (an absolute path), opened exclusively for writing
    and created 0666 less the umask like any new file. Not `tempfile`: its import (with `shutil`)
    took about 7 ms, a fifteenth of `rmbp filter`'s start-up."""
    directory, base = os.path.split(target)
    for attempt in range(100):
        temporary = os.path.join(directory, f".{base}.{os.getpid()}.{time.monotonic_ns()}.{attempt}.tmp")
        try:
            return os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), temporary
        except FileExistsError:
            continue
    raise InvalidInputError(f"output: cannot create a temporary file beside {str(target)!r}")
