"""Checks of a command's output paths, made before the command does any work, so that a bad path
fails in a second with a message naming the option instead of a traceback after minutes of work,
and so that no output ever replaces a file the user gave or lands inside a folder the user gave.

`os.path` only (no pathlib, no NumPy): `rmbp filter` runs these checks too, and its start-up is
measured (benches/RESULTS.md)."""

from __future__ import annotations

import os

from rmbp_rs import TYPE_CHECKING
from rmbp_rs._core import InvalidInputError

if TYPE_CHECKING:
    from typing import Iterable

__all__ = ["STDOUT", "check_output_files", "check_output_folder", "is_inside"]

# The path that means standard output, for the options whose help says so.
STDOUT = "-"


def is_inside(path: str, folder: str) -> bool:
    """Whether `path` is `folder` or lies below it, both compared as real paths (symlinks and
    `..` resolved), so that `seq/../seq/x` or a link into the folder is caught too."""
    real_path, real_folder = os.path.realpath(path), os.path.realpath(folder)
    if real_path == real_folder:
        return True
    prefix = real_folder if real_folder.endswith(os.sep) else real_folder + os.sep
    return real_path.startswith(prefix)


def _is_input(output: str, given: str) -> bool:
    """Whether writing `output` would replace the input file `given` or write into the input
    folder `given`."""
    if os.path.isdir(given):
        return is_inside(output, given)
    if os.path.realpath(output) == os.path.realpath(given):
        return True
    # A second hard link to the input: an atomic rename would leave the input's data as it is,
    # but the user named one of their files; refuse as for the file itself.
    return os.path.exists(output) and os.path.samefile(output, given)


def check_output_files(
    outputs: Iterable[tuple[str, str | None]],
    inputs: Iterable[tuple[str, str | None]] = (),
    *,
    stdout: Iterable[str] = (),
    suffixes: dict[str, str] | None = None,
    created_folders: Iterable[str] = (),
) -> None:
    """Refuses, with an `InvalidInputError` naming the option and the path, any of `outputs`
    (`(option, path)`; a `None` path is an output not asked for) that:

    - is `-` where the option is not in `stdout` (the options that document '-' as standard
      output), or is `-` for two options at once (their texts would interleave);
    - names a folder (an existing one, or a path ending in a separator);
    - is an input (`inputs`: `(argument, path)` of what the user gave, files or folders) or lies
      inside an input folder (an RGB-D sequence), compared as real paths;
    - is the same file as another of `outputs` (one would silently replace the other);
    - does not end in the suffix `suffixes[option]` (".png" for a writer that writes PNG only);
    - has no existing parent folder (the writers create no folders; `created_folders` are those
      the command itself creates before it writes).
    """
    stdout = set(stdout)
    suffixes = suffixes or {}
    created = {os.path.realpath(folder) for folder in created_folders}
    given_inputs = [(name, path) for name, path in inputs if path is not None and os.path.exists(path)]
    seen: dict[str, str] = {}
    for option, path in outputs:
        if path is None:
            continue
        if path == STDOUT:
            if option not in stdout:
                supported = f" (only {', '.join(sorted(stdout))} can write to standard output)" if stdout else ""
                raise InvalidInputError(f"{option}: '-' (standard output) is not supported for this output{supported}; give a file path")
            if STDOUT in seen:
                raise InvalidInputError(f"{option}: {seen[STDOUT]} already writes to standard output ('-'); give one of them a file path")
            seen[STDOUT] = option
            continue
        if not path:
            raise InvalidInputError(f"{option}: expected a file path, got ''")
        if path.endswith(os.sep) or (os.altsep is not None and path.endswith(os.altsep)) or os.path.isdir(path):
            raise InvalidInputError(f"{option}: {path!r} is a folder; give a file path")
        real = os.path.realpath(path)
        for name, given in given_inputs:
            if _is_input(path, given):
                if os.path.isdir(given):
                    raise InvalidInputError(
                        f"{option}: {path!r} lies inside the input folder {given!r} ({name}); refusing to write into an input"
                    )
                raise InvalidInputError(f"{option}: {path!r} is an input file ({name}); refusing to overwrite it")
        if real in seen:
            raise InvalidInputError(f"{option}: {path!r} is also the {seen[real]} output; give each output its own path")
        seen[real] = option
        # Last: a wrong name or a missing folder matters less than replacing an input or an output.
        suffix = suffixes.get(option)
        if suffix is not None and not path.lower().endswith(suffix):
            raise InvalidInputError(f"{option}: {path!r} does not end in {suffix}; this option writes {suffix[1:].upper()} only")
        directory = os.path.dirname(real)
        if not os.path.isdir(directory) and directory not in created:
            raise InvalidInputError(f"{option}: directory {directory!r} of {path!r} does not exist")


def check_output_folder(option: str, path: str, inputs: Iterable[tuple[str, str | None]] = ()) -> None:
    """Refuses an output folder (`option`'s `path`, which the command creates with its parents)
    that is or lies inside an input folder, or that cannot be a folder: the path, or the nearest
    of its parents that exists, is a file."""
    if not path:
        raise InvalidInputError(f"{option}: expected a folder path, got ''")
    for name, given in inputs:
        if given is not None and os.path.isdir(given) and is_inside(path, given):
            raise InvalidInputError(f"{option}: {path!r} lies inside the input folder {given!r} ({name}); refusing to write into an input")
    existing = os.path.abspath(path)
    while not os.path.exists(existing):
        existing = os.path.dirname(existing)
    if not os.path.isdir(existing):
        what = "is a file" if existing == os.path.abspath(path) else f"is inside {existing!r}, a file"
        raise InvalidInputError(f"{option}: {path!r} {what}, not a folder")
