"""Read PLY files (ASCII, binary little- and big-endian) into numpy arrays: any elements, scalar and list properties.

:func:`read_ply` returns every element as a :class:`PlyElement`: scalar properties as 1-D arrays, list properties
as a 2-D array when every row has the same length (triangle and quad meshes), else as flat values plus per-row
lengths. Binary elements are read with one ``numpy.frombuffer`` per element (rows of equal list lengths: the
common case of meshes); only an element whose list lengths vary is read row by row.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


class PlyError(ValueError):
    """A file that is not a well-formed PLY (the message names the file and what is wrong)."""


@dataclass
class PlyProperty:
    """One property of an element: scalar (``count_type`` None) or list."""

    name: str
    dtype: str
    count_type: str | None = None


@dataclass
class PlyElement:
    """One element (``vertex``, ``face``, ...) with its properties' values."""

    name: str
    count: int
    properties: list[PlyProperty] = field(default_factory=list)
    data: dict[str, np.ndarray] = field(default_factory=dict)
    """Scalar property -> ``(count,)``; list property -> ``(count, n)`` when all rows have n items, else flat
    values (see :attr:`lengths`)."""
    lengths: dict[str, np.ndarray] = field(default_factory=dict)
    """List property -> ``(count,)`` row lengths (always present for list properties)."""

    def __getitem__(self, name: str) -> np.ndarray:
        """The values of a property (KeyError naming the element's properties)."""
        if name not in self.data:
            raise KeyError(f"element {self.name!r} has no property {name!r} (has {[p.name for p in self.properties]})")
        return self.data[name]

    def list_rows(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """A list property as ``(flat values, row of each value)``, whatever its row lengths."""
        values, lengths = self[name], self.lengths[name]
        rows = np.repeat(np.arange(self.count), lengths)
        return values.reshape(-1), rows


@dataclass
class PlyData:
    """A parsed PLY file."""

    format: str
    elements: dict[str, PlyElement]
    comments: list[str]

    def __getitem__(self, name: str) -> PlyElement:
        """An element by name (KeyError naming the elements there are)."""
        if name not in self.elements:
            raise KeyError(f"no element {name!r} (found {list(self.elements)})")
        return self.elements[name]

    def __contains__(self, name: object) -> bool:
        """Whether the file has an element of that name."""
        return name in self.elements


def _parse_header(raw: bytes, path: Path) -> tuple[str, list[PlyElement], list[str], int]:
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise PlyError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    stop = raw.find(b"\n", end)
    body = len(raw) if stop < 0 else stop + 1
    lines = raw[:end].decode("ascii", errors="replace").splitlines()[1:]
    fmt = ""
    elements: list[PlyElement] = []
    comments: list[str] = []
    for number, line in enumerate(lines, start=2):
        words = line.split()
        if not words:
            continue
        key = words[0]
        if key == "format" and len(words) >= 2:
            fmt = words[1]
        elif key in ("comment", "obj_info"):
            comments.append(line[len(key) :].strip())
        elif key == "element" and len(words) == 3:
            try:
                elements.append(PlyElement(words[1], int(words[2])))
            except ValueError:
                raise PlyError(f"{path}: header line {number}: bad element count {words[2]!r}") from None
        elif key == "property" and elements:
            if len(words) == 5 and words[1] == "list" and words[2] in _TYPES and words[3] in _TYPES:
                elements[-1].properties.append(PlyProperty(words[4], _TYPES[words[3]], _TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1].properties.append(PlyProperty(words[2], _TYPES[words[1]]))
            else:
                raise PlyError(f"{path}: header line {number}: unsupported property {line.strip()!r}")
        else:
            raise PlyError(f"{path}: header line {number}: unexpected {line.strip()!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PlyError(f"{path}: unsupported or missing format {fmt!r}")
    if any(e.count < 0 for e in elements):
        raise PlyError(f"{path}: negative element count")
    return fmt, elements, comments, body


def _binary_element(buf: memoryview, offset: int, el: PlyElement, endian: str, path: Path) -> int:
    props = el.properties
    if el.count == 0:
        for p in props:
            el.data[p.name] = np.zeros((0,) if p.count_type is None else (0, 0), dtype=p.dtype)
            if p.count_type is not None:
                el.lengths[p.name] = np.zeros(0, dtype=np.int64)
        return offset
    # row layout guessed from the first row's list lengths; accepted when every row has the same lengths
    fields: list[tuple[str, str] | tuple[str, str, tuple[int]]] = []
    pos = offset
    for i, p in enumerate(props):
        if p.count_type is None:
            fields.append((f"p{i}", endian + p.dtype))
            pos += np.dtype(p.dtype).itemsize
        else:
            size = np.dtype(p.count_type).itemsize
            if pos + size > len(buf):
                raise PlyError(f"{path}: element {el.name!r} is truncated")
            n = int(np.frombuffer(buf, dtype=endian + p.count_type, count=1, offset=pos)[0])
            fields += [(f"n{i}", endian + p.count_type), (f"p{i}", endian + p.dtype, (n,))]
            pos += size + n * np.dtype(p.dtype).itemsize
    row = np.dtype(fields)  # type: ignore[arg-type]
    if offset + row.itemsize * el.count <= len(buf):
        table = np.frombuffer(buf, dtype=row, count=el.count, offset=offset)
        uniform = all(
            np.all(table[f"n{i}"] == row[f"p{i}"].shape[0]) for i, p in enumerate(props) if p.count_type is not None
        )
        if uniform:
            for i, p in enumerate(props):
                values = np.ascontiguousarray(table[f"p{i}"]).astype(p.dtype, copy=False)
                el.data[p.name] = values
                if p.count_type is not None:
                    el.lengths[p.name] = np.full(el.count, values.shape[1], dtype=np.int64)
            return offset + row.itemsize * el.count
    # lists of varying length: row by row
    columns: dict[str, list[np.ndarray]] = {p.name: [] for p in props}
    pos = offset
    for _ in range(el.count):
        for p in props:
            if p.count_type is None:
                size = np.dtype(p.dtype).itemsize
                if pos + size > len(buf):
                    raise PlyError(f"{path}: element {el.name!r} is truncated")
                columns[p.name].append(np.frombuffer(buf, dtype=endian + p.dtype, count=1, offset=pos))
                pos += size
            else:
                size = np.dtype(p.count_type).itemsize
                if pos + size > len(buf):
                    raise PlyError(f"{path}: element {el.name!r} is truncated")
                n = int(np.frombuffer(buf, dtype=endian + p.count_type, count=1, offset=pos)[0])
                pos += size
                item = np.dtype(p.dtype).itemsize
                if pos + n * item > len(buf):
                    raise PlyError(f"{path}: element {el.name!r} is truncated")
                columns[p.name].append(np.frombuffer(buf, dtype=endian + p.dtype, count=n, offset=pos))
                pos += n * item
    for p in props:
        parts = columns[p.name]
        el.data[p.name] = np.concatenate(parts).astype(p.dtype)
        if p.count_type is not None:
            el.lengths[p.name] = np.array([x.size for x in parts], dtype=np.int64)
    return pos


def _ascii_elements(text: str, elements: list[PlyElement], path: Path) -> None:
    lines = text.splitlines()
    at = 0
    for el in elements:
        rows = []
        while len(rows) < el.count:
            if at >= len(lines):
                raise PlyError(f"{path}: element {el.name!r} is truncated ({len(rows)} of {el.count} rows)")
            if lines[at].strip():
                rows.append(lines[at].split())
            at += 1
        widths = {len(r) for r in rows}
        scalar_only = all(p.count_type is None for p in el.properties)
        if scalar_only and widths == {len(el.properties)}:
            table = np.array(rows, dtype=object).reshape(el.count, len(el.properties))
            for i, p in enumerate(el.properties):
                el.data[p.name] = _column(table[:, i], p.dtype, path, el.name)
            continue
        columns: dict[str, list[list[str]]] = {p.name: [] for p in el.properties}
        for number, r in enumerate(rows):
            k = 0
            for p in el.properties:
                if p.count_type is None:
                    columns[p.name].append(r[k : k + 1])
                    k += 1
                else:
                    try:
                        n = int(r[k])
                    except (IndexError, ValueError):
                        raise PlyError(f"{path}: element {el.name!r} row {number}: bad list length") from None
                    columns[p.name].append(r[k + 1 : k + 1 + n])
                    k += 1 + n
            if k != len(r):
                raise PlyError(f"{path}: element {el.name!r} row {number}: {len(r)} values, expected {k}")
        for p in el.properties:
            parts = columns[p.name]
            flat = _column(np.array([v for part in parts for v in part], dtype=object), p.dtype, path, el.name)
            if p.count_type is None:
                el.data[p.name] = flat
                continue
            lengths = np.array([len(part) for part in parts], dtype=np.int64)
            el.lengths[p.name] = lengths
            uniform = lengths.size and np.all(lengths == lengths[0])
            el.data[p.name] = flat.reshape(el.count, int(lengths[0])) if uniform else flat


def _column(values: np.ndarray, dtype: str, path: Path, element: str) -> np.ndarray:
    try:
        if dtype.startswith("f"):
            return values.astype(np.float64).astype(dtype)
        return values.astype(np.int64).astype(dtype)
    except (TypeError, ValueError):
        raise PlyError(f"{path}: element {element!r}: a value is not a number of type {dtype}") from None


def read_ply(path: str | os.PathLike[str]) -> PlyData:
    """Read a PLY file (see the module docstring).

    Raises:
        FileNotFoundError: No such file.
        PlyError: Not a PLY, an unsupported header line, or a truncated body.
    """
    p = Path(path)
    raw = p.read_bytes()
    fmt, elements, comments, body = _parse_header(raw, p)
    if fmt == "ascii":
        _ascii_elements(raw[body:].decode("ascii", errors="replace"), elements, p)
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        buf = memoryview(raw)
        offset = body
        for el in elements:
            offset = _binary_element(buf, offset, el, endian, p)
    return PlyData(fmt, {e.name: e for e in elements}, comments)
