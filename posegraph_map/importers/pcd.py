"""Organized coloured PCD files (PCL's Point Cloud Data format, v0.7): read and write.

An *organized* cloud has ``WIDTH x HEIGHT`` points stored row by row, one per pixel of the
camera that produced it, so point ``(v, u)`` is the back-projection of pixel ``(u, v)``.
Missing points are NaN. Points are in the camera frame, metres.

Colour comes as PCL's packed ``rgb`` (a float32 whose bits are ``0x00RRGGBB``), as
``rgba`` (uint32 ``0xAARRGGBB``) or as separate ``r g b`` fields. ``DATA`` may be
``ascii``, ``binary`` or ``binary_compressed`` (LZF, decoded in pure Python: slow for big
clouds, fine for tests and occasional files).

    points_hw3, rgb_hw3 = read_organized_pcd("cloud_000.pcd")   # float32 NaN-missing, uint8
    write_organized_pcd("out.pcd", points_hw3, rgb_hw3, binary=True)
"""

from __future__ import annotations

import logging
import os
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from posegraph_map.errors import InputError

log = logging.getLogger(__name__)

_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
          ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}
_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


@dataclass
class PcdHeader:
    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    width: int
    height: int
    viewpoint: list[float]
    points: int
    data: str  # ascii | binary | binary_compressed

    def dtype(self, path: Path) -> np.dtype:
        """numpy structured dtype of one point (fields with COUNT > 1 become sub-arrays)."""
        items = []
        for name, size, typ, count in zip(self.fields, self.sizes, self.types, self.counts):
            code = _TYPES.get((typ, size))
            if code is None:
                raise InputError(path, f"field '{name}' has unsupported TYPE {typ} SIZE {size}", "header")
            items.append((name, code) if count == 1 else (name, code, (count,)))
        # PCL pads with fields named '_'; numpy needs unique names
        seen: dict[str, int] = {}
        unique = []
        for item in items:
            n = item[0]
            seen[n] = seen.get(n, 0) + 1
            unique.append(((n if seen[n] == 1 else f"{n}_{seen[n]}"),) + item[1:])
        return np.dtype(unique)


# --------------------------------------------------------------------------- reading


def _parse_header(path: Path, blob: bytes) -> tuple[PcdHeader, int]:
    values: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = blob.find(b"\n", offset)
        if end < 0:
            raise InputError(path, "header ends before its DATA line (not a PCD file?)")
        line = blob[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *rest = line.split()
        key = key.upper()
        if key not in _HEADER_KEYS:
            raise InputError(path, f"unknown header line {line[:40]!r} (not a PCD file?)", "header")
        values[key] = rest
        if key == "DATA":
            break
    for key in ("FIELDS", "WIDTH", "HEIGHT", "DATA"):
        if key not in values:
            raise InputError(path, f"header has no {key} line", "header")
    fields = values["FIELDS"]
    n = len(fields)
    try:
        sizes = [int(v) for v in values.get("SIZE", ["4"] * n)]
        types = [v.upper() for v in values.get("TYPE", ["F"] * n)]
        counts = [int(v) for v in values.get("COUNT", ["1"] * n)]
        width, height = int(values["WIDTH"][0]), int(values["HEIGHT"][0])
        viewpoint = [float(v) for v in values.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])]
        points = int(values.get("POINTS", [str(width * height)])[0])
    except (ValueError, IndexError) as err:
        raise InputError(path, f"malformed header ({err})", "header") from err
    if not (len(sizes) == len(types) == len(counts) == n):
        raise InputError(path, f"FIELDS, SIZE, TYPE and COUNT disagree in length ({n}, {len(sizes)}, {len(types)}, {len(counts)})", "header")
    if points != width * height:
        raise InputError(path, f"POINTS {points} is not WIDTH x HEIGHT = {width * height}", "header")
    data = values["DATA"][0].lower() if values["DATA"] else ""
    if data not in ("ascii", "binary", "binary_compressed"):
        raise InputError(path, f"unknown DATA {data!r} (expected ascii, binary or binary_compressed)", "header")
    return PcdHeader(fields, sizes, types, counts, width, height, viewpoint, points, data), offset


def lzf_decompress(data: bytes, expected_size: int) -> bytes:
    """Decode LZF (liblzf's format, used by PCL's binary_compressed)."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            out += data[i : i + ctrl + 1]
            i += ctrl + 1
            continue
        length = ctrl >> 5
        if length == 7:
            length += data[i]
            i += 1
        ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise ValueError("LZF back-reference before the start of the data")
        if ref + length <= len(out):
            out += out[ref : ref + length]
        else:  # overlapping copy: repeat byte by byte
            for k in range(length):
                out.append(out[ref + k])
    if len(out) != expected_size:
        raise ValueError(f"LZF data decodes to {len(out)} bytes, header says {expected_size}")
    return bytes(out)


def _ascii_values(path: Path, body: bytes) -> np.ndarray:
    text = body.decode("ascii", errors="replace")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # numpy warns (not raises) on a bad token
            return np.fromstring(text, dtype=np.float64, sep=" ")
    except (ValueError, DeprecationWarning) as err:
        raise InputError(path, f"ASCII data has a non-numeric value ({err})") from err


def _ascii_column(values: np.ndarray, name: str, code: str) -> np.ndarray:
    if name == "rgb" and code == "<f4":
        # PCL writes the packed float as an unsigned integer in ASCII files; others (older
        # PCL) write the float itself, always below 1e-37. Read integers as the bit pattern.
        as_int = (values >= 1.0) | (values == 0.0)
        bits = np.where(as_int, np.nan_to_num(values).astype(np.uint64) & 0xFFFFFFFF, 0).astype(np.uint32)
        bits[~as_int] = values[~as_int].astype(np.float32).view(np.uint32)
        return bits.view(np.float32)
    if code.lstrip("<")[0] == "f":
        return values.astype(code)
    return np.nan_to_num(values).astype(np.int64).astype(code)


def read_pcd_table(path: str | Path) -> tuple[PcdHeader, np.ndarray]:
    """Any PCD file as (header, structured array of ``POINTS`` records)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "PCD file is missing")
    blob = path.read_bytes()
    header, offset = _parse_header(path, blob)
    dtype = header.dtype(path)
    body = blob[offset:]
    if header.data == "binary":
        need = dtype.itemsize * header.points
        if len(body) < need:
            raise InputError(path, f"binary data is {len(body)} bytes, {header.points} points need {need}")
        return header, np.frombuffer(body, dtype=dtype, count=header.points).copy()
    if header.data == "binary_compressed":
        if len(body) < 8:
            raise InputError(path, "binary_compressed data has no size words")
        compressed, raw = struct.unpack("<II", body[:8])
        try:
            plain = lzf_decompress(body[8 : 8 + compressed], raw) if raw else b""
        except (ValueError, IndexError) as err:
            raise InputError(path, f"binary_compressed data is corrupt ({err})") from err
        # the decompressed block is field by field (structure of arrays)
        table = np.zeros(header.points, dtype=dtype)
        pos = 0
        for name in dtype.names:
            sub = dtype.fields[name][0]
            nbytes = sub.itemsize * header.points
            if pos + nbytes > len(plain):
                raise InputError(path, "binary_compressed data is shorter than its fields need")
            base = sub.base if sub.shape else sub
            table[name] = np.frombuffer(plain[pos : pos + nbytes], dtype=base).reshape((header.points,) + sub.shape)
            pos += nbytes
        return header, table
    # ascii
    values = _ascii_values(path, body)
    per_point = sum(header.counts)
    if values.size != per_point * header.points:
        raise InputError(path, f"ASCII data has {values.size} values, {header.points} points x {per_point} need {per_point * header.points}")
    tokens = values.reshape(header.points, per_point)
    table = np.zeros(header.points, dtype=dtype)
    col = 0
    for name, count in zip(dtype.names, header.counts):
        code = dtype.fields[name][0].base.str
        if count == 1:
            table[name] = _ascii_column(tokens[:, col], name, code)
        else:
            for k in range(count):
                table[name][:, k] = _ascii_column(tokens[:, col + k], name, code)
        col += count
    return header, table


def _colour_from_table(path: Path, header: PcdHeader, table: np.ndarray) -> np.ndarray:
    names = table.dtype.names
    if "rgb" in names or "rgba" in names:
        name = "rgb" if "rgb" in names else "rgba"
        packed = np.ascontiguousarray(table[name])
        if packed.dtype.itemsize != 4 or packed.ndim != 1:
            raise InputError(path, f"field '{name}' must be one 4-byte value per point", "header")
        bits = packed.view(np.uint32)
        return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=1).astype(np.uint8)
    if all(c in names for c in "rgb"):
        return np.stack([np.asarray(table[c]) for c in "rgb"], axis=1).astype(np.uint8)
    raise InputError(path, f"has no colour field (need rgb, rgba or r g b; found {' '.join(header.fields)})", "header")


def read_organized_pcd(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an organized coloured PCD: (points HxWx3 float32, NaN = no point; rgb HxWx3 uint8)."""
    path = Path(path)
    header, table = read_pcd_table(path)
    for c in "xyz":
        if c not in table.dtype.names:
            raise InputError(path, f"has no '{c}' field (found {' '.join(header.fields)})", "header")
    if header.height <= 1:
        raise InputError(path, f"is not an organized cloud (HEIGHT {header.height}, WIDTH {header.width}); need one point per pixel", "header")
    if any(abs(a - b) > 1e-9 for a, b in zip(header.viewpoint, [0, 0, 0, 1, 0, 0, 0])):
        log.warning("%s: ignoring non-identity VIEWPOINT %s (points are taken as camera-frame)", path, header.viewpoint)
    xyz = np.stack([np.asarray(table[c], dtype=np.float32) for c in "xyz"], axis=1)
    rgb = _colour_from_table(path, header, table)
    h, w = header.height, header.width
    return xyz.reshape(h, w, 3), rgb.reshape(h, w, 3)


# --------------------------------------------------------------------------- writing


def pack_rgb_float(rgb_n3: np.ndarray) -> np.ndarray:
    """PCL's packed colour: float32 whose bits are 0x00RRGGBB."""
    c = np.asarray(rgb_n3, dtype=np.uint32)
    return ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32).view(np.float32)


def write_organized_pcd(path: str | Path, points_hw3: np.ndarray, rgb_hw3: np.ndarray, binary: bool = True) -> None:
    """Write an organized ``x y z rgb`` PCD (packed-float colour), atomically.

    ``points_hw3``: HxWx3 camera-frame metres, NaN where there is no point.
    ``rgb_hw3``: HxWx3 uint8. ``binary`` False writes ASCII (rgb as PCL does: the packed
    bits as an unsigned integer).
    """
    path = Path(path)
    pts = np.asarray(points_hw3, dtype=np.float32)
    rgb = np.asarray(rgb_hw3)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise ValueError(f"points must be HxWx3, got shape {pts.shape}")
    if rgb.shape != pts.shape:
        raise ValueError(f"rgb shape {rgb.shape} differs from points shape {pts.shape}")
    if rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8, got {rgb.dtype}")
    h, w = pts.shape[:2]
    n = h * w
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        f"WIDTH {w}\nHEIGHT {h}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {'binary' if binary else 'ascii'}\n"
    )
    flat = pts.reshape(n, 3)
    packed = pack_rgb_float(rgb.reshape(n, 3))
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(header.encode("ascii"))
        if binary:
            table = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
            table["x"], table["y"], table["z"], table["rgb"] = flat[:, 0], flat[:, 1], flat[:, 2], packed
            f.write(table.tobytes())
        else:
            # %.9g round-trips float32; nan prints as 'nan', which PCL reads
            table = np.column_stack([flat.astype(np.float64), packed.view(np.uint32).astype(np.float64)])
            np.savetxt(f, table, fmt="%.9g %.9g %.9g %d")
    os.replace(tmp, path)
