"""The versioned on-disk format of a 3D cloud primitive set (``.cfprim``).

The primitive is simulated once and then read many times, frame by frame, by the mapping and rendering
stages, so the format is built to be memory-mapped: a small self-describing JSON header followed by the raw
arrays, each 64-byte aligned, and a checksum trailer so corruption is caught instead of rendered. Layout
(all integers little-endian)::

    offset 0   8 bytes   magic  b"\\x89CFPRIM\\n"  (high byte and newline catch text-mode / 7-bit mangling)
    offset 8   uint32    format version (FORMAT_VERSION)
    offset 12  uint32    header length H in bytes
    offset 16  H bytes   UTF-8 JSON header: format_version, n_frames, n_particles, frame_dt_s, units,
                         params, stats, writer, arrays {name: {dtype, shape, offset}}, checksum {algorithm,
                         offset}
               ...       zero padding so that every array starts at a multiple of 64
               ...       positions (F,N,3) <f4, cloud_water (F,N) <f4, temperature (F,N) <f4,
                         birth_frame (N,) <i4, each C-ordered at its header offset
    checksum.offset  32  blake2b-256 digest of every byte before the trailer; the file ends here

No pickle is involved anywhere: reading a file never executes anything from it.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import struct
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from cumuliform import __version__
from cumuliform.atomic import atomic_output
from cumuliform.primitive.primitive_set import PrimitiveSet

__all__ = ["FORMAT_VERSION", "SUFFIX", "PrimitiveFileError", "read_primitive", "write_primitive"]

FORMAT_VERSION = 1
SUFFIX = ".cfprim"

MAGIC = b"\x89CFPRIM\n"
_PREFIX = struct.Struct("<8sII")  # magic, format version, header length
_ALIGN = 64
_CHECKSUM_ALGORITHM = "blake2b-256"
_DIGEST_SIZE = 32
_MAX_HEADER_BYTES = 64 * 1024 * 1024  # a bigger header means a corrupt length field, not a real header
_CHUNK_BYTES = 4 * 1024 * 1024  # streaming unit for writing and for checksum verification

# Array name -> on-disk dtype, in file order; shapes follow from (frames, particles), see _expected_shapes.
_ARRAY_DTYPES: dict[str, np.dtype] = {
    "positions": np.dtype("<f4"),
    "cloud_water": np.dtype("<f4"),
    "temperature": np.dtype("<f4"),
    "birth_frame": np.dtype("<i4"),
}
_HEADER_KEYS = (
    "format_version",
    "n_frames",
    "n_particles",
    "frame_dt_s",
    "units",
    "params",
    "stats",
    "arrays",
    "checksum",
)


class PrimitiveFileError(ValueError):
    """A primitive file could not be read; the message is one line naming the file and the problem."""

    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        message = f"cannot read primitive file {path}: {problem}"
        super().__init__(message.replace("\r", " ").replace("\n", " "))

    def __reduce__(self) -> tuple[Any, ...]:
        # Rebuild from (path, problem) so the error survives pickling, e.g. out of a worker process.
        return (type(self), (self.path, self.problem))


def _expected_shapes(n_frames: int, n_particles: int) -> dict[str, tuple[int, ...]]:
    return {
        "positions": (n_frames, n_particles, 3),
        "cloud_water": (n_frames, n_particles),
        "temperature": (n_frames, n_particles),
        "birth_frame": (n_particles,),
    }


def _align(offset: int) -> int:
    return -(-offset // _ALIGN) * _ALIGN


# --------------------------------------------------------------------------------------------- writing


def _json_default(value: Any) -> Any:
    """Accept numpy scalars (solver statistics are often np.float64/np.int64) but nothing opaque."""
    if isinstance(value, np.generic) and value.ndim == 0 and value.dtype.kind in "biuf":
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _validate(primitive: PrimitiveSet) -> dict[str, np.ndarray]:
    """Check a PrimitiveSet is storable and return its arrays as numpy arrays (not yet converted).

    Validation happens before anything touches the disk, so a bad primitive never produces a file.
    """
    arrays: dict[str, np.ndarray] = {}
    for name, disk_dtype in _ARRAY_DTYPES.items():
        value = getattr(primitive, name)
        try:
            arr = np.asarray(value)
        except Exception as exc:  # e.g. ragged lists
            raise ValueError(f"{name}: cannot be converted to an array ({exc})") from exc
        allowed = "iu" if disk_dtype.kind == "i" else "fiu"
        if arr.dtype.kind not in allowed:
            wanted = "integer" if disk_dtype.kind == "i" else "real numeric"
            raise ValueError(f"{name}: dtype {arr.dtype} is not {wanted}, cannot store it as {disk_dtype.name}")
        arrays[name] = arr

    positions = arrays["positions"]
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise ValueError(f"positions: shape {positions.shape} is not (frames, particles, 3)")
    n_frames, n_particles = positions.shape[:2]
    if n_frames < 1 or n_particles < 1:
        raise ValueError(f"positions: shape {positions.shape} has no frames or no particles")
    for name, shape in _expected_shapes(n_frames, n_particles).items():
        if arrays[name].shape != shape:
            raise ValueError(f"{name}: shape {arrays[name].shape} does not match positions, expected {shape}")

    birth = arrays["birth_frame"]
    if birth.min() < 0 or birth.max() >= n_frames:
        raise ValueError(f"birth_frame: values must lie in [0, {n_frames}), found [{birth.min()}, {birth.max()}]")
    if np.any(np.diff(birth) < 0):
        raise ValueError("birth_frame: must be non-decreasing (particles are numbered in order of birth)")

    dt = primitive.frame_dt_s
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.integer, np.floating)):
        raise ValueError(f"frame_dt_s: {dt!r} is not a number")
    if not (math.isfinite(float(dt)) and float(dt) > 0):
        raise ValueError(f"frame_dt_s: {dt!r} is not a positive finite number")
    if not isinstance(primitive.units, str):
        raise ValueError(f"units: {primitive.units!r} is not a string")
    for name in ("params", "stats"):
        value = getattr(primitive, name)
        if not isinstance(value, dict):
            raise ValueError(f"{name}: must be a dict, got {type(value).__name__}")
        try:
            json.dumps(value, default=_json_default)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name}: not JSON-compatible ({exc})") from exc
    return arrays


def _build_header(primitive: PrimitiveSet, arrays: dict[str, np.ndarray]) -> tuple[bytes, dict[str, int], int]:
    """Lay the arrays out after the header and return (header bytes, array offsets, trailer offset).

    Offsets are absolute, but where the data starts depends on the header's own length, so iterate to a
    fixed point; it settles in one or two rounds because the data start only moves in 64-byte steps.
    """
    data_start = _align(_PREFIX.size + 1024)
    while True:
        offsets: dict[str, int] = {}
        cursor = data_start
        for name, disk_dtype in _ARRAY_DTYPES.items():
            offsets[name] = cursor
            cursor = _align(cursor + arrays[name].size * disk_dtype.itemsize)
        last = list(_ARRAY_DTYPES)[-1]
        trailer_offset = offsets[last] + arrays[last].size * _ARRAY_DTYPES[last].itemsize
        header = {
            "format_version": FORMAT_VERSION,
            "writer": f"cumuliform {__version__}",
            "n_frames": primitive.n_frames,
            "n_particles": primitive.n_particles,
            "frame_dt_s": float(primitive.frame_dt_s),
            "units": primitive.units,
            "params": primitive.params,
            "stats": primitive.stats,
            "arrays": {
                name: {"dtype": dt.str, "shape": list(arrays[name].shape), "offset": offsets[name]}
                for name, dt in _ARRAY_DTYPES.items()
            },
            "checksum": {"algorithm": _CHECKSUM_ALGORITHM, "offset": trailer_offset},
        }
        blob = json.dumps(header, default=_json_default, ensure_ascii=False, indent=1).encode("utf-8")
        needed = _align(_PREFIX.size + len(blob))
        if needed <= data_start:
            return blob, offsets, trailer_offset
        data_start = needed


def _write_array(f: BinaryIO, hasher: Any, arr: np.ndarray, disk_dtype: np.dtype) -> None:
    """Write ``arr`` as C-ordered ``disk_dtype`` in bounded chunks of leading-axis rows.

    Converting row blocks rather than the whole array keeps memory flat even for a float64 source of
    many frames, and hashing as we go avoids reading the file back.
    """
    row_bytes = max(1, (arr.size // max(1, arr.shape[0])) * disk_dtype.itemsize)
    rows_per_chunk = max(1, _CHUNK_BYTES // row_bytes)
    for start in range(0, arr.shape[0], rows_per_chunk):
        block = np.ascontiguousarray(arr[start : start + rows_per_chunk], dtype=disk_dtype)
        data = memoryview(block).cast("B")
        f.write(data)
        hasher.update(data)


def _write_bytes(f: BinaryIO, hasher: Any, data: bytes) -> None:
    f.write(data)
    hasher.update(data)


def write_primitive(path: str | os.PathLike[str], primitive: PrimitiveSet) -> Path:
    """Write ``primitive`` to ``path`` atomically and return the path.

    The data goes to a hidden temp file in the same directory, is fsynced, and only then renamed over the
    target, so readers (and a crash at any moment) see either the old file or the complete new one. The
    path is used as given; ``SUFFIX`` is the conventional suffix for callers that choose names.
    """
    target = Path(path)
    arrays = _validate(primitive)
    blob, offsets, trailer_offset = _build_header(primitive, arrays)

    with atomic_output(target) as f:
        hasher = hashlib.blake2b(digest_size=_DIGEST_SIZE)
        _write_bytes(f, hasher, _PREFIX.pack(MAGIC, FORMAT_VERSION, len(blob)))
        _write_bytes(f, hasher, blob)
        position = _PREFIX.size + len(blob)
        for name, disk_dtype in _ARRAY_DTYPES.items():
            _write_bytes(f, hasher, b"\x00" * (offsets[name] - position))
            _write_array(f, hasher, arrays[name], disk_dtype)
            position = offsets[name] + arrays[name].size * disk_dtype.itemsize
        assert position == trailer_offset
        f.write(hasher.digest())
    return target


# --------------------------------------------------------------------------------------------- reading


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _parse_header(path: Path, blob: bytes, version: int, data_floor: int) -> dict[str, Any]:
    """Decode and check the header so every later step can trust its types, shapes and offsets."""
    try:
        header = json.loads(blob.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise PrimitiveFileError(path, f"header is not valid UTF-8 ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise PrimitiveFileError(path, f"header is not valid JSON ({exc.msg} at char {exc.pos})") from None
    if not isinstance(header, dict):
        raise PrimitiveFileError(path, f"header is a JSON {type(header).__name__}, expected an object")
    missing = [key for key in _HEADER_KEYS if key not in header]
    if missing:
        raise PrimitiveFileError(path, f"header is missing keys: {', '.join(missing)}")

    if header["format_version"] != version:
        raise PrimitiveFileError(
            path, f"header format_version {header['format_version']!r} disagrees with the file's version {version}"
        )
    n_frames, n_particles = header["n_frames"], header["n_particles"]
    for key, value in (("n_frames", n_frames), ("n_particles", n_particles)):
        if not _is_int(value) or value < 1:
            raise PrimitiveFileError(path, f"header {key} is {value!r}, expected a positive integer")
    dt = header["frame_dt_s"]
    if not isinstance(dt, (int, float)) or isinstance(dt, bool) or not (math.isfinite(dt) and dt > 0):
        raise PrimitiveFileError(path, f"header frame_dt_s is {dt!r}, expected a positive number")
    if not isinstance(header["units"], str):
        raise PrimitiveFileError(path, f"header units is {header['units']!r}, expected a string")
    for key in ("params", "stats"):
        if not isinstance(header[key], dict):
            raise PrimitiveFileError(path, f"header {key} is a {type(header[key]).__name__}, expected an object")

    arrays = header["arrays"]
    if not isinstance(arrays, dict) or set(arrays) != set(_ARRAY_DTYPES):
        found = sorted(arrays) if isinstance(arrays, dict) else type(arrays).__name__
        raise PrimitiveFileError(path, f"header arrays are {found}, expected {sorted(_ARRAY_DTYPES)}")
    # Arrays must be aligned, inside the data region and non-overlapping (checked after sorting by offset).
    extents: list[tuple[int, int, str]] = []
    for name, shape in _expected_shapes(n_frames, n_particles).items():
        entry = arrays[name]
        if not isinstance(entry, dict) or not {"dtype", "shape", "offset"} <= set(entry):
            raise PrimitiveFileError(path, f"header entry for array {name} needs dtype, shape and offset")
        if entry["dtype"] != _ARRAY_DTYPES[name].str:
            raise PrimitiveFileError(
                path, f"array {name} has dtype {entry['dtype']!r}, expected {_ARRAY_DTYPES[name].str!r}"
            )
        if not isinstance(entry["shape"], list) or tuple(entry["shape"]) != shape:
            raise PrimitiveFileError(path, f"array {name} has shape {entry['shape']!r}, expected {list(shape)}")
        offset = entry["offset"]
        if not _is_int(offset) or offset < data_floor or offset % _ALIGN:
            raise PrimitiveFileError(
                path, f"array {name} has offset {offset!r}, expected a multiple of {_ALIGN} >= {data_floor}"
            )
        extents.append((offset, offset + math.prod(shape) * _ARRAY_DTYPES[name].itemsize, name))
    extents.sort()
    for (_, end, name), (start, _, next_name) in zip(extents, extents[1:]):
        if start < end:
            raise PrimitiveFileError(path, f"arrays {name} and {next_name} overlap in the header's layout")

    checksum = header["checksum"]
    if not isinstance(checksum, dict) or checksum.get("algorithm") != _CHECKSUM_ALGORITHM:
        raise PrimitiveFileError(path, f"header checksum is {checksum!r}, expected algorithm {_CHECKSUM_ALGORITHM!r}")
    if not _is_int(checksum.get("offset")) or checksum["offset"] < extents[-1][1]:
        raise PrimitiveFileError(
            path, f"header checksum offset {checksum.get('offset')!r} lies before the end of the array data"
        )
    return header


def _verify_checksum(path: Path, f: BinaryIO, trailer_offset: int) -> None:
    """Hash the file in fixed-size chunks so verifying a multi-gigabyte animation needs little memory."""
    hasher = hashlib.blake2b(digest_size=_DIGEST_SIZE)
    buffer = bytearray(min(_CHUNK_BYTES, max(1, trailer_offset)))
    view = memoryview(buffer)
    f.seek(0)
    remaining = trailer_offset
    while remaining > 0:
        n = f.readinto(view[: min(len(buffer), remaining)])
        if not n:
            raise PrimitiveFileError(path, "file ended while verifying its checksum (truncated while reading?)")
        hasher.update(view[:n])
        remaining -= n
    stored = f.read(_DIGEST_SIZE)
    actual = hasher.digest()
    if not hmac.compare_digest(stored, actual):
        raise PrimitiveFileError(
            path, f"checksum mismatch, the file is corrupt (stored {stored.hex()[:16]}..., computed {actual.hex()[:16]}...)"
        )


def read_primitive(path: str | os.PathLike[str], verify: bool = True) -> PrimitiveSet:
    """Open a primitive file, returning its arrays as read-only memory maps of the file.

    Memory maps let later stages touch one frame at a time without loading the animation. ``verify``
    (default) streams the whole file through the checksum first; pass False only when the file was just
    verified and reading speed matters. Every failure raises PrimitiveFileError naming the file.
    """
    path = Path(path)
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise PrimitiveFileError(path, "no such file") from None
    except IsADirectoryError:
        raise PrimitiveFileError(path, "is a directory, not a file") from None
    except OSError as exc:
        raise PrimitiveFileError(path, exc.strerror or str(exc)) from None

    with f:
        try:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise PrimitiveFileError(path, "file is empty (0 bytes)")
            prefix = f.read(_PREFIX.size)
        except IsADirectoryError:
            raise PrimitiveFileError(path, "is a directory, not a file") from None
        except OSError as exc:
            raise PrimitiveFileError(path, exc.strerror or str(exc)) from None

        if prefix[: len(MAGIC)] != MAGIC[: len(prefix)]:
            raise PrimitiveFileError(
                path, f"not a cumuliform primitive file (starts with {prefix[:8]!r}, expected {MAGIC!r})"
            )
        if len(prefix) < _PREFIX.size:
            raise PrimitiveFileError(path, f"truncated: only {size} bytes, too short for the file prefix")
        _, version, header_len = _PREFIX.unpack(prefix)
        if version > FORMAT_VERSION:
            raise PrimitiveFileError(
                path,
                f"written by a newer cumuliform, format version {version}, this one reads up to {FORMAT_VERSION}",
            )
        if version < 1:
            raise PrimitiveFileError(path, f"unsupported format version {version}")
        if header_len > _MAX_HEADER_BYTES:
            raise PrimitiveFileError(path, f"header length {header_len} is implausible, the file is corrupt")
        if _PREFIX.size + header_len > size:
            raise PrimitiveFileError(
                path, f"truncated: {size} bytes, but the header alone needs {_PREFIX.size + header_len}"
            )
        header = _parse_header(path, f.read(header_len), version, _PREFIX.size + header_len)

        trailer_offset = header["checksum"]["offset"]
        expected_size = trailer_offset + _DIGEST_SIZE
        if size < expected_size:
            raise PrimitiveFileError(path, f"truncated: {size} bytes, but the header says {expected_size}")
        if size > expected_size:
            raise PrimitiveFileError(
                path, f"{size - expected_size} unexpected bytes after the checksum trailer, the file is corrupt"
            )
        if verify:
            _verify_checksum(path, f, trailer_offset)

        # Map through the already-open handle so every array comes from the same file we checked, even if
        # the path is atomically replaced meanwhile; the maps stay valid after the handle closes.
        maps: dict[str, np.memmap] = {}
        for name, entry in header["arrays"].items():
            maps[name] = np.memmap(
                f, dtype=np.dtype(entry["dtype"]), mode="r", offset=entry["offset"], shape=tuple(entry["shape"])
            )

    # Cheap and catches a corrupt file read with verify=False before it turns into silent indexing bugs.
    birth = maps["birth_frame"]
    n_frames = header["n_frames"]
    if birth.min() < 0 or birth.max() >= n_frames or np.any(np.diff(birth) < 0):
        raise PrimitiveFileError(path, f"birth_frame is not non-decreasing within [0, {n_frames})")

    return PrimitiveSet(
        positions=maps["positions"],
        cloud_water=maps["cloud_water"],
        temperature=maps["temperature"],
        birth_frame=maps["birth_frame"],
        frame_dt_s=float(header["frame_dt_s"]),
        params=header["params"],
        stats=header["stats"],
        units=header["units"],
    )
