"""Reading and writing files the way every command does, with no NumPy (so that `rmbp filter`
need not import it): UTF-8 text with errors that name the argument, and atomic writes that never
replace the user's inputs and give the new file the usual permissions."""

from __future__ import annotations

import os
import time
from pathlib import Path

from rmbp_rs._core import InvalidInputError

__all__ = ["publish_mode", "read_text", "write_atomically"]


def read_text(path: str | os.PathLike[str], what: str) -> str:
    """The UTF-8 text of `path`; a missing or unreadable file is an `InvalidInputError` naming
    `what` (the argument) and the path."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InvalidInputError(f"{what}: no such file {str(path)!r}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{what}: cannot read {str(path)!r} ({exc})") from None


def publish_mode(path: str | os.PathLike[str]) -> None:
    """Gives a file made by `tempfile.mkstemp` (always 0600) the permissions any newly created
    file gets, 0666 less the process umask, before it is renamed into place."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def write_atomically(path: str | os.PathLike[str], text: str, *, protect: tuple[Path, ...] = ()) -> None:
    """Writes `text` to `path` through a temporary file and a rename, so a reader never sees half a
    file; refuses to replace any path in `protect` (the user's inputs)."""
    path = Path(path)
    target = path.resolve()
    for guarded in protect:
        if guarded.exists() and target.exists() and os.path.samefile(guarded, target):
            raise InvalidInputError(f"output: {str(path)!r} is an input file; refusing to overwrite it")
    directory = target.parent
    if not directory.is_dir():
        raise InvalidInputError(f"output: directory {str(directory)!r} does not exist")
    handle, temporary = _create_beside(target)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(text)
        os.replace(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def _create_beside(target: Path) -> tuple[int, Path]:
    """A new temporary file next to `target`, opened exclusively for writing and created 0666 less
    the umask like any new file. Not `tempfile`: its import (with `shutil`) took about 7 ms, a
    fifteenth of `rmbp filter`'s start-up."""
    for attempt in range(100):
        temporary = target.with_name(f".{target.name}.{os.getpid()}.{time.monotonic_ns()}.{attempt}.tmp")
        try:
            return os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), temporary
        except FileExistsError:
            continue
    raise InvalidInputError(f"output: cannot create a temporary file beside {str(target)!r}")
