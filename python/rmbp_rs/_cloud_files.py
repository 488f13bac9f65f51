"""Integrity checks for point-cloud files, run before Open3D reads them.

Open3D's readers (0.20) accept broken files without an error: a truncated PLY comes back with
every point its header declares, the missing ones (0, 0, 0); a PTS file with fewer lines than
its count, or an ascii PCD with a short line, comes back padded with uninitialised memory; a
line of an `.xyz` file that is not three numbers is dropped. The checks here read the header
(PLY, PCD) and compare the declared sizes with the file's length, or parse the text strictly;
binary bodies are never parsed, only sized.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import BinaryIO

import numpy as np

from rmbp_rs._core import InvalidInputError

__all__ = ["check_cloud_file"]

# A header longer than this is not a header: it saves reading a whole binary file by lines.
_MAX_HEADER_BYTES = 1 << 20

_PLY_TYPE_SIZES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1,
    "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4,
    "float": 4, "float32": 4,
    "double": 8, "float64": 8,
}  # fmt: skip
_PLY_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")
_PLURALS = {"vertex": "vertices", "face": "faces", "edge": "edges"}

# Open3D's PTS reader knows these field counts: x y z, x y z i, x y z r g b, x y z i r g b.
_PTS_FIELDS = {3: (), 4: (), 6: (3, 4, 5), 7: (4, 5, 6)}
# The minimum numbers per line Open3D's readers of the plain-text formats scan (a line with
# fewer is dropped, with more is read for its first ones).
_TEXT_COLUMNS = {"xyz": 3, "xyzn": 6, "xyzrgb": 6}


def check_cloud_file(path: str | os.PathLike[str], name: str, *, format: str | None = None) -> int:
    """The number of points the file at `path` declares (PLY, PCD, PTS) or holds (XYZ).

    Raises `InvalidInputError` naming `name` (the argument) and the file when the file is
    truncated, has a malformed header, or has a data line that is not the right count of
    numbers (with its line number). `format` is as for `open3d.io.read_point_cloud`: `"ply"`,
    `"pcd"`, `"pts"`, `"xyz"`, `"xyzn"` or `"xyzrgb"`; by default the file's suffix.
    """
    path = Path(path)
    kind = format if format is not None else path.suffix.lower().lstrip(".")
    try:
        if path.stat().st_size == 0:
            raise _fail(path, name, "is empty (0 bytes)")
        if kind == "ply":
            return _check_ply(path, name)
        if kind == "pcd":
            return _check_pcd(path, name)
        if kind == "pts":
            return _check_pts(path, name)
        if kind in _TEXT_COLUMNS:
            lines = _read_text(path).split("\n")
            return _check_rows(path, name, lines, 1, columns=None, min_columns=_TEXT_COLUMNS[kind])
    except OSError as exc:
        raise InvalidInputError(f"{name}: cannot read {str(path)!r} ({exc})") from None
    raise InvalidInputError(f"{name}: {str(path)!r}: no integrity check for point-cloud format {kind!r}")


def _fail(path: Path, name: str, what: str) -> InvalidInputError:
    return InvalidInputError(f"{name}: {str(path)!r} {what}")


def _read_text(path: Path, offset: int = 0) -> str:
    with path.open("rb") as stream:
        stream.seek(offset)
        return stream.read().decode("utf-8", errors="replace")


def _header_lines(stream: BinaryIO, path: Path, name: str, kind: str, last: str) -> list[str]:
    """The header's lines, up to and including the one whose first word is `last`; the stream
    is left at the first byte after it."""
    lines: list[str] = []
    while stream.tell() < _MAX_HEADER_BYTES:
        raw = stream.readline(_MAX_HEADER_BYTES)
        if not raw:
            break
        line = raw.decode("ascii", errors="replace").strip()
        lines.append(line)
        if line.split()[:1] == [last]:
            return lines
    where = f"in its first {stream.tell():,} bytes (not a {kind} file, or cut inside its header)"
    raise _fail(path, name, f"has no {last!r} line {where}")


# --- PLY ----------------------------------------------------------------------------------------


class _PlyElement:
    def __init__(self, name: str, count: int) -> None:
        self.name = name
        self.count = count
        self.properties: list[str] = []
        # Bytes of one instance; with list properties the least (every list empty).
        self.size = 0
        self.has_list = False

    def describe(self, binary: bool) -> str:
        plural = _PLURALS.get(self.name, f"{self.name!r} elements")
        if not binary:
            return f"{self.count:,} {plural}"
        size = f"at least {self.size}" if self.has_list else f"{self.size}"
        return f"{self.count:,} {plural} of {size} bytes"


def _check_ply(path: Path, name: str) -> int:
    with path.open("rb") as stream:
        magic = stream.readline(16).strip()
        if magic != b"ply":
            raise _fail(path, name, f"is not a PLY file (its first line is {magic[:16]!r}, expected b'ply')")
        lines = _header_lines(stream, path, name, "PLY", "end_header")
        header_bytes = stream.tell()
    file_bytes = path.stat().st_size
    body_bytes = file_bytes - header_bytes

    ply_format: str | None = None
    elements: list[_PlyElement] = []
    for number, line in enumerate(lines, start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info", "end_header"):
            continue
        malformed = f"has a malformed PLY header: line {number} is {line!r}"
        if words[0] == "format":
            if len(words) != 3 or words[1] not in _PLY_FORMATS:
                raise _fail(path, name, malformed)
            ply_format = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise _fail(path, name, malformed)
            elements.append(_PlyElement(words[1], int(words[2])))
        elif words[0] == "property":
            if not elements:
                raise _fail(path, name, malformed)
            element = elements[-1]
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _PLY_TYPE_SIZES or words[3] not in _PLY_TYPE_SIZES:
                    raise _fail(path, name, malformed)
                element.size += _PLY_TYPE_SIZES[words[2]]
                element.has_list = True
            elif len(words) == 3 and words[1] in _PLY_TYPE_SIZES:
                element.size += _PLY_TYPE_SIZES[words[1]]
            else:
                raise _fail(path, name, malformed)
            element.properties.append(words[-1])
        else:
            raise _fail(path, name, malformed)
    if ply_format is None:
        raise _fail(path, name, "has a PLY header without a 'format' line")
    vertex = next((e for e in elements if e.name == "vertex"), None)
    if vertex is None or not {"x", "y", "z"} <= set(vertex.properties):
        raise _fail(path, name, "has no 'element vertex' with properties x, y, z in its PLY header")

    declared = " and ".join(e.describe(ply_format != "ascii") for e in elements if e.count)
    if ply_format == "ascii":
        _check_ply_ascii(path, name, elements, len(lines) + 2, header_bytes, declared)
        return vertex.count
    # With a list property the body's length depends on the lists' lengths, which only a full
    # parse would give; the least length still catches a file cut short in the vertices, which
    # Open3D and most writers put first.
    least = sum(e.count * e.size for e in elements)
    exact = not any(e.has_list and e.count for e in elements)
    if body_bytes < least:
        at_least = "" if exact else "at least "
        raise _fail(
            path,
            name,
            f"is truncated: its header declares {declared} ({at_least}{least:,} bytes after the header), "
            f"the file holds {body_bytes:,}",
        )
    if exact and body_bytes > least:
        raise _fail(
            path,
            name,
            f"holds {body_bytes:,} bytes after its header, which declares {declared} ({least:,} bytes): "
            "the header's counts or property types do not match the data",
        )
    return vertex.count


def _check_ply_ascii(
    path: Path, name: str, elements: list[_PlyElement], first_line: int, header_bytes: int, declared: str
) -> None:
    lines = _read_text(path, header_bytes).split("\n")
    # In ascii PLY every element instance is one line.
    nonblank = [index for index, line in enumerate(lines) if line.strip()]
    expected = sum(e.count for e in elements)
    if len(nonblank) < expected:
        held = f"the file holds {len(nonblank):,} data lines"
        raise _fail(path, name, f"is truncated: its header declares {declared} ({expected:,} lines), {held}")
    if len(nonblank) > expected:
        more = f"more than the {expected:,} its header declares ({declared})"
        raise _fail(path, name, f"holds {len(nonblank):,} data lines, {more}")
    # The first element's lines are checked number by number when it has no list property (the
    # vertices, in every writer we know); a list element's lines vary in length.
    first = next((e for e in elements if e.count), None)
    if first is not None and first.name == "vertex" and not first.has_list:
        vertex_lines = lines[: nonblank[first.count - 1] + 1]
        _check_rows(path, name, vertex_lines, first_line, columns=len(first.properties), min_columns=None)


# --- PCD ----------------------------------------------------------------------------------------


def _check_pcd(path: Path, name: str) -> int:
    with path.open("rb") as stream:
        lines = _header_lines(stream, path, name, "PCD", "DATA")
        header_bytes = stream.tell()
        compressed_sizes = stream.read(8)
    body_bytes = path.stat().st_size - header_bytes

    fields: list[str] = []
    values: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        key = "FIELDS" if words[0] == "COLUMNS" else words[0]
        values[key] = words[1:]
        if key == "FIELDS":
            fields = words[1:]

    def integers(key: str, default: list[int]) -> list[int]:
        if key not in values:
            return default
        try:
            numbers = [int(v) for v in values[key]]
        except ValueError:
            numbers = []
        if len(numbers) != len(default) or min(numbers, default=0) < 0:
            raise _fail(path, name, f"has a malformed PCD header: {key} {' '.join(values[key])!r} for {len(fields)} fields")
        return numbers

    if not {"x", "y", "z"} <= set(fields):
        raise _fail(path, name, f"has no fields x, y, z in its PCD header (FIELDS {' '.join(fields)!r})")
    sizes = integers("SIZE", [4] * len(fields))
    counts = integers("COUNT", [1] * len(fields))
    width = integers("WIDTH", [0])[0]
    height = integers("HEIGHT", [1])[0]
    points = integers("POINTS", [width * height])[0]
    point_bytes = sum(size * count for size, count in zip(sizes, counts))
    data = values["DATA"][0] if values["DATA"] else ""
    declared = f"{points:,} points of {point_bytes} bytes"

    if data == "ascii":
        body = _read_text(path, header_bytes).split("\n")
        rows = _check_rows(path, name, body, len(lines) + 1, columns=sum(counts), min_columns=None)
        if rows != points:
            what = "is truncated" if rows < points else "holds more points than its header declares"
            raise _fail(path, name, f"{what}: its header declares POINTS {points:,}, the file holds {rows:,} data lines")
    elif data == "binary":
        expected = points * point_bytes
        if body_bytes < expected:
            raise _fail(
                path,
                name,
                f"is truncated: its header declares {declared} ({expected:,} bytes after the header), "
                f"the file holds {body_bytes:,}",
            )
        if body_bytes > expected:
            raise _fail(
                path,
                name,
                f"holds {body_bytes:,} bytes after its header, which declares {declared} ({expected:,} bytes): "
                "the header's POINTS, SIZE or COUNT do not match the data",
            )
    elif data == "binary_compressed":
        # The body is two little-endian uint32 (compressed, uncompressed size) and the LZF block.
        if len(compressed_sizes) < 8:
            raise _fail(
                path,
                name,
                "is truncated: its binary_compressed data lacks the 8-byte size prefix "
                f"(the file holds {body_bytes:,} bytes after the header)",
            )
        compressed, uncompressed = struct.unpack("<II", compressed_sizes)
        if uncompressed != points * point_bytes:
            raise _fail(
                path,
                name,
                f"is corrupt: its compressed block unpacks to {uncompressed:,} bytes, "
                f"the header declares {declared} ({points * point_bytes:,} bytes)",
            )
        if body_bytes < 8 + compressed:
            raise _fail(
                path,
                name,
                f"is truncated: its compressed block is {compressed:,} bytes, "
                f"the file holds {body_bytes - 8:,} after the header's size prefix",
            )
    else:
        raise _fail(path, name, f"has a malformed PCD header: DATA {data!r} (expected ascii, binary or binary_compressed)")
    return points


# --- PTS ----------------------------------------------------------------------------------------


def _check_pts(path: Path, name: str) -> int:
    lines = _read_text(path).split("\n")
    first = lines[0].strip()
    if not first.isdigit() or int(first) == 0:
        raise _fail(path, name, f"is not a PTS file: its first line {first[:40]!r} is not a point count >= 1")
    count = int(first)
    body = lines[1:]
    while body and not body[-1].strip():
        body.pop()
    # Open3D reads exactly `count` lines after the first, a blank one as a failed point.
    for number, line in enumerate(body[:count], start=2):
        if not line.strip():
            raise _fail(path, name, f"has a blank line {number} among its {count:,} point lines")
    if len(body) < count:
        raise _fail(path, name, f"is truncated: its first line declares {count:,} points, {len(body):,} lines follow")
    if len(body) > count:
        only = f"Open3D would read only the first {count:,}"
        raise _fail(path, name, f"holds {len(body):,} point lines, its first line declares {count:,} ({only})")
    _check_rows(path, name, body, 2, columns=None, min_columns=3, allowed=set(_PTS_FIELDS))
    fields = len(body[0].split())
    integer_columns = _PTS_FIELDS[fields]
    if integer_columns:
        # Open3D scans r g b with %d, which stops at a '.' and fails the line.
        try:
            np.loadtxt(body, dtype=np.int64, comments=None, ndmin=2, usecols=integer_columns)
        except ValueError as exc:
            for number, line in enumerate(body, start=2):
                words = line.split()
                for column in integer_columns:
                    if not words[column].lstrip("+-").isdigit():
                        raise _fail(
                            path,
                            name,
                            f"has a malformed line {number}: colour {words[column]!r} is not an integer, "
                            f"in {line.strip()[:80]!r}",
                        ) from None
            raise _fail(path, name, f"has colours NumPy cannot read as integers ({exc})") from None
    return count


# --- rows of numbers ----------------------------------------------------------------------------


def _check_rows(
    path: Path,
    name: str,
    lines: list[str],
    first_line: int,
    *,
    columns: int | None,
    min_columns: int | None,
    allowed: set[int] | None = None,
) -> int:
    """The number of non-blank `lines`, each of which must be the same count of numbers:
    `columns` exactly, or at least `min_columns` (and one of `allowed`). `first_line` is the
    file's line number of `lines[0]`, for the error message."""
    rows = [line for line in lines if line.strip()]
    if not rows:
        return 0
    try:
        width = np.loadtxt(rows, dtype=np.float64, comments=None, ndmin=2).shape[1]
        if _columns_fit(width, columns, min_columns, allowed):
            return len(rows)
        numpy_error = f"{width} columns"
    except ValueError as exc:
        numpy_error = str(exc)
    # The slow path, only for a bad file: find the first offending line and its number.
    expected = columns if columns is not None else len(rows[0].split())
    for number, line in enumerate(lines, start=first_line):
        words = line.split()
        if not words:
            continue
        if len(words) != expected or not _columns_fit(len(words), columns, min_columns, allowed):
            want = _describe_columns(columns, min_columns, allowed, expected)
            raise _fail(path, name, f"has a malformed line {number}: {len(words)} values, expected {want}: {line.strip()[:80]!r}")
        for word in words:
            try:
                float(word)
            except ValueError:
                what = f"{word!r} is not a number, in {line.strip()[:80]!r}"
                raise _fail(path, name, f"has a malformed line {number}: {what}") from None
    raise _fail(path, name, f"has lines NumPy cannot read as numbers ({numpy_error})")


def _columns_fit(width: int, columns: int | None, min_columns: int | None, allowed: set[int] | None) -> bool:
    if columns is not None:
        return width == columns
    return width >= (min_columns or 1) and (allowed is None or width in allowed)


def _describe_columns(columns: int | None, min_columns: int | None, allowed: set[int] | None, expected: int) -> str:
    if columns is not None:
        return f"{columns}"
    if allowed is not None:
        counts = sorted(allowed)
        choice = ", ".join(str(c) for c in counts[:-1]) + f" or {counts[-1]}"
        return f"{expected} (as on the first data line)" if expected in allowed else choice
    if expected >= (min_columns or 1):
        return f"{expected} (as on the first data line)"
    return f"at least {min_columns}"
