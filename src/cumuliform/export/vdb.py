"""OpenVDB (``.vdb``) files of voxel grids: a small writer (and a reader of what it writes), in pure numpy.

No pip-installable OpenVDB writer exists, so this module writes the file format itself; it is checked against
the reference library (OpenVDB 10, ``pyopenvdb`` and ``vdb_print``) by ``tests/test_export_vdb.py``. See
``docs/openvdb.md`` for loading the files in Blender and Houdini.

What is written
---------------
* One file holds one or more **float grids** (``{"density": array, "temperature": array, ...}``), each a
  3-D array indexed ``[z, y, x]`` like every cumuliform volume (``GridSpec.shape`` is ``(nz, ny, nx)``),
  stored as float32 (or float16 with ``half=True``).
* **Placement**: all grids of a file share one ``transform``: a ``VolumeTransform(origin, voxel_size)`` or any
  object with those attributes (a ``cumuliform.volume.GridSpec`` works as is). ``origin`` is the world
  ``(x, y, z)`` of the **min corner** of voxel ``[0, 0, 0]``, metres; ``voxel_size`` an edge in metres (or
  ``(dx, dy, dz)``). Array element ``[k, j, i]`` becomes the VDB voxel at index coordinate ``(i, j, k)``
  (OpenVDB's ijk are x, y, z), and the VDB index-to-world map is ``world = ijk * voxel_size + origin +
  voxel_size / 2``: OpenVDB puts voxel *centres* at integer ijk, so voxel ``(i, j, k)``'s centre is at
  ``origin + ((i, j, k) + 0.5) * voxel_size``, exactly what ``GridSpec.voxel_centres`` says (a
  ``UniformScaleTranslateMap``, or ``ScaleTranslateMap`` for unequal edges). Axes are cumuliform's world axes,
  z up.
* **Sparse**: the standard OpenVDB tree (``Tree_float_5_4_3``: root -> 32^3 internal -> 16^3 internal -> 8^3
  leaves). Background value 0. A voxel is **active** when its stored value is not 0 and ``|value| >
  threshold`` (default ``threshold=0``: every non-zero voxel); voxels at or under the threshold are written as
  inactive background 0, so nothing is lost at the default. Only 8^3 leaves holding an active voxel are
  written, and only their active values (OpenVDB's own "active mask" compression: per node the flag
  ``NO_MASK_OR_INACTIVE_VALS``, as every fog volume OpenVDB writes). No tiles.
* **Grid class** "fog volume" (metadata ``class``; ``grid_class=`` changes it per grid), with the metadata
  OpenVDB's own writer adds (``name``, ``file_bbox_min``/``file_bbox_max``, ``file_voxel_count``,
  ``file_mem_bytes`` (an estimate of OpenVDB's in-memory size), ``file_compression``,
  ``is_saved_as_half_float``), plus ``creator`` and ``cumuliform_shape`` (the array's ``(nx, ny, nz)``, for
  ``read_vdb``). File metadata: ``creator: cumuliform``. The file's UUID is random unless ``file_uuid`` is given
  (cumuliform's runs derive it from the scene and step, so a frame always has the same bytes); grid offsets
  are written, so readers can seek to one grid.
* **Compression**: ``"none"`` (default; what OpenVDB itself writes for fog volumes: it drops zip for them) or
  ``"zip"`` (zlib per node, OpenVDB's ``COMPRESS_ZIP``; each chunk is stored raw when zlib does not make it
  smaller, as OpenVDB does). Blosc is not written (its codec is not in the standard library).
* **Half floats** (``half=True``, or a collection of grid names): values stored as IEEE float16, the grid type
  name gets OpenVDB's ``_HalfFloat`` suffix and ``is_saved_as_half_float`` is true; readers get float32 back.
  Values are rounded to float16 *before* the active test, so a value that rounds to 0 is background; a value
  beyond float16's range (65504) is an error, not an infinity.

Format: OpenVDB file version 224 (written by every OpenVDB since 3.0 and read by all of them), library version
field 10.0. Little-endian, as OpenVDB writes on every platform it supports.

The file is written atomically (``cumuliform.atomic.atomic_output``): a failure leaves the old file or none,
never a torn one, and no temp file.

``read_vdb`` reads what ``write_vdb`` writes (and other uncompressed or zip-compressed float 5-4-3 grids,
tiles included; not Blosc): for round-trip tests and quick looks. The reference reader is OpenVDB itself.
"""

from __future__ import annotations

import io
import math
import os
import struct
import uuid
import zlib
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np

from cumuliform.atomic import atomic_output

__all__ = [
    "GRID_TYPE",
    "VdbGrid",
    "VdbGridInfo",
    "VolumeTransform",
    "read_vdb",
    "write_vdb",
]

# --- format constants (OpenVDB io) --------------------------------------------------------------------------

MAGIC = 0x56444220  # " BDV" read as a little-endian int64
FILE_VERSION = 224  # OPENVDB_FILE_VERSION_MULTIPASS_IO: current since OpenVDB 3
LIBRARY_VERSION = (10, 0)
GRID_TYPE = "Tree_float_5_4_3"
HALF_SUFFIX = "_HalfFloat"
COMPRESS_NONE, COMPRESS_ZIP, COMPRESS_ACTIVE_MASK, COMPRESS_BLOSC = 0x0, 0x1, 0x2, 0x4
# per-node flag saying which inactive values are stored (io/Compression.h)
NO_MASK_OR_INACTIVE_VALS, NO_MASK_AND_MINUS_BG, NO_MASK_AND_ONE_INACTIVE_VAL = 0, 1, 2
MASK_AND_NO_INACTIVE_VALS, MASK_AND_ONE_INACTIVE_VAL, MASK_AND_TWO_INACTIVE_VALS, NO_MASK_AND_ALL_VALS = 3, 4, 5, 6
GRID_CLASSES = ("unknown", "level set", "fog volume", "staggered")

# tree configuration 5-4-3: log2 of each node's width in children, and in voxels
LOG2_LEAF, LOG2_INNER, LOG2_UPPER = 3, 4, 5
LEAF_TOTAL = LOG2_LEAF                     # a leaf spans 8 voxels
INNER_TOTAL = LEAF_TOTAL + LOG2_INNER      # a 16^3 node spans 128 voxels
UPPER_TOTAL = INNER_TOTAL + LOG2_UPPER     # a 32^3 node spans 4096 voxels
INT32_MIN, INT32_MAX = -(2 ** 31), 2 ** 31 - 1
FLOAT16_MAX = 65504.0

Compression = Literal["none", "zip"]


@dataclass(frozen=True)
class VolumeTransform:
    """Where a grid sits in the world.

    origin:     world (x, y, z) of the min corner of voxel [0, 0, 0], metres.
    voxel_size: voxel edge, metres: one number, or (dx, dy, dz).
    """

    origin: tuple[float, float, float]
    voxel_size: float | tuple[float, float, float]


@dataclass(frozen=True)
class VdbGridInfo:
    """What ``write_vdb`` wrote for one grid."""

    name: str
    active_voxels: int
    leaf_count: int
    bbox_min: tuple[int, int, int] | None  # index (x, y, z) of the active voxels' bounding box; None when empty
    bbox_max: tuple[int, int, int] | None
    half: bool


@dataclass
class VdbGrid:
    """One grid as ``read_vdb`` found it."""

    name: str
    grid_type: str
    half: bool
    background: float
    metadata: dict[str, Any]
    scale: tuple[float, float, float]        # index -> world: world = ijk * scale + translation
    translation: tuple[float, float, float]
    map_type: str
    leaves: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = field(repr=False)
    """leaf origin (x, y, z) -> (values (8, 8, 8) float32 [x, y, z], active (8, 8, 8) bool)"""
    tiles: list[tuple[tuple[int, int, int], int, float, bool]] = field(repr=False)
    """(origin (x, y, z), width in voxels, value, active) of every tile"""

    @property
    def active_voxels(self) -> int:
        return (sum(int(a.sum()) for _, a in self.leaves.values())
                + sum(w ** 3 for _, w, _, on in self.tiles if on))

    def dense(self, shape: tuple[int, int, int] | None = None) -> np.ndarray:
        """The values over index [0, shape) as a float32 ``[z, y, x]`` array; ``shape`` (nz, ny, nx) defaults to
        the ``cumuliform_shape`` metadata, else to just past the highest leaf."""
        if shape is None:
            if "cumuliform_shape" in self.metadata:
                nx, ny, nz = self.metadata["cumuliform_shape"]
                shape = (nz, ny, nx)
            else:
                hi = np.zeros(3, np.int64)
                for o in self.leaves:
                    hi = np.maximum(hi, np.array(o) + 8)
                shape = (int(hi[2]), int(hi[1]), int(hi[0]))
        nz, ny, nx = (int(n) for n in shape)
        out = np.full((nx, ny, nz), self.background, np.float32)
        for (x0, y0, z0), w, value, _ in self.tiles:
            out[max(x0, 0):max(x0 + w, 0), max(y0, 0):max(y0 + w, 0), max(z0, 0):max(z0 + w, 0)] = value
        for (x0, y0, z0), (values, _) in self.leaves.items():
            if x0 >= nx or y0 >= ny or z0 >= nz or x0 + 8 <= 0 or y0 + 8 <= 0 or z0 + 8 <= 0:
                continue
            sx, sy, sz = max(-x0, 0), max(-y0, 0), max(-z0, 0)
            ex, ey, ez = min(8, nx - x0), min(8, ny - y0), min(8, nz - z0)
            out[x0 + sx:x0 + ex, y0 + sy:y0 + ey, z0 + sz:z0 + ez] = values[sx:ex, sy:ey, sz:ez]
        return np.ascontiguousarray(out.transpose(2, 1, 0))

    def index_to_world(self, ijk: Any) -> np.ndarray:
        """World (x, y, z) of index coordinates (x, y, z): voxel centres at integers."""
        return np.asarray(ijk, np.float64) * np.array(self.scale) + np.array(self.translation)


# --- checking the arguments ---------------------------------------------------------------------------------


def _transform_parts(transform: Any) -> tuple[np.ndarray, np.ndarray]:
    try:
        origin, size = transform.origin, transform.voxel_size
    except AttributeError:
        raise ValueError(f"transform {transform!r} is invalid: expected a VolumeTransform(origin, voxel_size) or "
                         "an object with origin and voxel_size attributes") from None
    o = np.array(origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise ValueError(f"transform origin {origin!r} is invalid: expected three finite numbers (x, y, z), metres")
    s = np.array(size, dtype=np.float64).reshape(-1)
    if s.shape == (1,):
        s = np.repeat(s, 3)
    if s.shape != (3,) or not (np.isfinite(s).all() and (s > 0).all()):
        raise ValueError(f"transform voxel_size {size!r} is invalid: expected a finite number > 0 metres "
                         "(or three, dx, dy, dz)")
    return o, s


def _per_grid(value: Any, names: Collection[str], what: str, default: Any) -> dict[str, Any]:
    if isinstance(value, Mapping):
        unknown = set(value) - set(names)
        if unknown:
            raise ValueError(f"{what} names grids that are not written: {sorted(unknown)}")
        return {n: value.get(n, default) for n in names}
    return {n: value for n in names}


def _check_grid(name: Any, array: Any) -> np.ndarray:
    if not isinstance(name, str) or not name or "\x1e" in name:
        raise ValueError(f"grid name {name!r} is invalid: expected a non-empty string")
    a = np.asarray(array)
    if a.ndim != 3 or min(a.shape) < 1:
        raise ValueError(f"grids[{name!r}] has shape {a.shape}: expected a 3-D array [z, y, x] of at least one voxel")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)) or a.dtype == np.bool_:
        raise ValueError(f"grids[{name!r}] has dtype {a.dtype}: expected real numbers")
    if max(a.shape) > INT32_MAX:
        raise ValueError(f"grids[{name!r}] is too large for OpenVDB's 32-bit coordinates")
    a = a.astype(np.float32, copy=False)
    if not np.isfinite(a).all():
        raise ValueError(f"grids[{name!r}] holds NaN or infinite values: a VDB grid must be finite")
    return a


def _meta_item(name: str, value: Any) -> tuple[str, bytes]:
    """(type name, value bytes) of one metadata value, OpenVDB's types."""
    if isinstance(value, str):
        return "string", value.encode("utf-8")
    if isinstance(value, (bool, np.bool_)):
        return "bool", struct.pack("<B", bool(value))
    if isinstance(value, (int, np.integer)):
        return "int64", struct.pack("<q", int(value))
    if isinstance(value, (float, np.floating)):
        return "double", struct.pack("<d", float(value))
    if isinstance(value, (tuple, list, np.ndarray)) and len(value) == 3:
        if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value):
            return "vec3i", struct.pack("<3i", *(int(v) for v in value))
        if all(isinstance(v, (int, float, np.integer, np.floating)) for v in value):
            return "vec3d", struct.pack("<3d", *(float(v) for v in value))
    raise ValueError(f"metadata {name!r} = {value!r} is invalid: expected str, bool, int, float or a 3-tuple")


# --- bytes --------------------------------------------------------------------------------------------------


def _string(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("<I", len(b)) + b


def _metamap(items: Mapping[str, Any]) -> bytes:
    out = [struct.pack("<I", len(items))]
    for name in sorted(items):  # OpenVDB's MetaMap is a sorted map
        type_name, value = _meta_item(name, items[name])
        out += [_string(name), _string(type_name), struct.pack("<I", len(value)), value]
    return b"".join(out)


def _transform_bytes(origin: np.ndarray, size: np.ndarray) -> bytes:
    translation = origin + 0.5 * size  # voxel (0, 0, 0)'s centre
    uniform = size[0] == size[1] == size[2]
    inverse = 1.0 / size
    parts = [translation, size, np.abs(size), inverse, inverse * inverse, inverse / 2]
    map_type = "UniformScaleTranslateMap" if uniform else "ScaleTranslateMap"
    return _string(map_type) + np.concatenate(parts).astype("<f8").tobytes()


def _chunk(data: bytes, zipped: bool) -> bytes:
    """A node's value array: raw, or as OpenVDB's zip chunk (int64 size, then zlib data; negative size = raw)."""
    if not zipped:
        return data
    packed = zlib.compress(data, 6) if data else b""
    if data and len(packed) < len(data):
        return struct.pack("<q", len(packed)) + packed
    return struct.pack("<q", -len(data)) + data


@dataclass
class _Tree:
    """The leaves of one grid, in the order OpenVDB serializes them."""

    coords: np.ndarray     # (n, 3) int64 leaf block coordinates (x, y, z) (voxel index // 8)
    masks: np.ndarray      # (n, 64) uint8: each leaf's value mask, OpenVDB's bit order
    values: np.ndarray     # active values of all leaves, leaf after leaf, each in leaf offset order
    counts: np.ndarray     # (n,) active values per leaf
    active: int
    bbox: tuple[tuple[int, int, int], tuple[int, int, int]] | None


def _build_tree(stored: np.ndarray, active: np.ndarray) -> _Tree:
    """Cut a [z, y, x] grid into 8^3 leaves; keep those with an active voxel, in tree order."""
    nz, ny, nx = stored.shape
    bz, by, bx = -(-nz // 8), -(-ny // 8), -(-nx // 8)
    if (bz * 8, by * 8, bx * 8) == stored.shape:
        vals, on = stored, active
    else:  # pad to whole leaves
        vals = np.zeros((bz * 8, by * 8, bx * 8), np.float32)
        vals[:nz, :ny, :nx] = stored
        on = np.zeros(vals.shape, bool)
        on[:nz, :ny, :nx] = active
    on6 = on.reshape(bz, 8, by, 8, bx, 8)
    iz, iy, ix = np.nonzero(on6.any(axis=(1, 3, 5)))
    # tree order: root children by (x, y, z) origin; inside a node, children by offset (x-major)
    order = np.lexsort((iz & 15, iy & 15, ix & 15, (iz >> 4) & 31, (iy >> 4) & 31, (ix >> 4) & 31,
                        iz >> 9, iy >> 9, ix >> 9))
    ix, iy, iz = ix[order], iy[order], iz[order]
    # a leaf's 512 values are x-major, z fastest (LeafNode::coordToOffset): [z, y, x] blocks -> [x, y, z]
    leaf_mask = on6[iz, :, iy, :, ix, :].transpose(0, 3, 2, 1).reshape(-1, 512)
    leaf_vals = vals.reshape(bz, 8, by, 8, bx, 8)[iz, :, iy, :, ix, :].transpose(0, 3, 2, 1).reshape(-1, 512)
    counts = leaf_mask.sum(axis=1)
    n_active = int(counts.sum())
    bbox = None
    if n_active:
        ax = [np.nonzero(active.any(axis=axes))[0] for axes in ((0, 1), (0, 2), (1, 2))]  # x, y, z
        bbox = (tuple(int(a[0]) for a in ax), tuple(int(a[-1]) for a in ax))
    return _Tree(
        coords=np.stack([ix, iy, iz], axis=1).astype(np.int64),
        masks=np.packbits(leaf_mask, axis=1, bitorder="little"),
        values=leaf_vals[leaf_mask],
        counts=counts,
        active=n_active,
        bbox=bbox,
    )


def _mask_bytes(offsets: np.ndarray, size: int) -> bytes:
    bits = np.zeros(size, bool)
    bits[offsets] = True
    return np.packbits(bits, bitorder="little").tobytes()


def _tree_bytes(tree: _Tree, half: bool, zipped: bool) -> tuple[bytes, bytes, int]:
    """(topology, buffers, estimated memory) of a tree, as Tree::writeTopology / writeBuffers write them."""
    coords = tree.coords
    n = len(coords)
    # an internal node holding only children: no active tile values to store, so the flag and an empty array
    # (which a zip stream writes as a zero size; a half-float stream writes nothing at all)
    empty_values = bytes([NO_MASK_OR_INACTIVE_VALS]) + (_chunk(b"", True) if zipped and not half else b"")
    upper = coords >> (UPPER_TOTAL - LEAF_TOTAL)   # which 4096^3 node
    inner = coords >> (INNER_TOTAL - LEAF_TOTAL)   # which 128^3 node
    # leaves come in tree order, so each node's leaves are one run: find where the runs start
    new_upper = np.ones(n, bool)
    new_upper[1:] = (upper[1:] != upper[:-1]).any(axis=1)
    new_inner = np.ones(n, bool)
    new_inner[1:] = (inner[1:] != inner[:-1]).any(axis=1)
    upper_starts = np.append(np.nonzero(new_upper)[0], n)
    inner_starts = np.append(np.nonzero(new_inner)[0], n)
    n_upper, n_inner = len(upper_starts) - 1, len(inner_starts) - 1
    topo = [struct.pack("<fII", 0.0, 0, n_upper)]  # background, tiles, children
    upper_size, inner_size = 1 << (3 * LOG2_UPPER), 1 << (3 * LOG2_INNER)
    q = 0  # next inner node
    for i, j in zip(upper_starts[:-1], upper_starts[1:]):
        u = np.unique(inner[i:j], axis=0) & ((1 << LOG2_UPPER) - 1)
        u_off = (u[:, 0] << (2 * LOG2_UPPER)) | (u[:, 1] << LOG2_UPPER) | u[:, 2]
        topo += [struct.pack("<3i", *(int(c) << UPPER_TOTAL for c in upper[i])),
                 _mask_bytes(u_off, upper_size), bytes(upper_size // 8), empty_values]
        while q < n_inner and inner_starts[q] < j:
            k, m = inner_starts[q], inner_starts[q + 1]
            leaf = coords[k:m] & ((1 << LOG2_INNER) - 1)
            l_off = (leaf[:, 0] << (2 * LOG2_INNER)) | (leaf[:, 1] << LOG2_INNER) | leaf[:, 2]
            topo += [_mask_bytes(l_off, inner_size), bytes(inner_size // 8), empty_values,
                     tree.masks[k:m].tobytes()]
            q += 1

    dtype = "<f2" if half else "<f4"
    data = tree.values.astype(dtype).tobytes()
    size = 2 if half else 4
    ends = (np.cumsum(tree.counts) * size).tolist()
    masks = tree.masks.tobytes()
    flag = bytes([NO_MASK_OR_INACTIVE_VALS])
    bufs = []
    start = 0
    for q, end in enumerate(ends):  # per leaf: value mask, flag, active values
        bufs += [masks[64 * q:64 * q + 64], flag, _chunk(data[start:end], zipped)]
        start = end
    # OpenVDB's memUsage, roughly: leaf = mask + origin + buffer; internal = value/child table + two masks
    mem = 128 + n * (64 + 12 + 16 + 512 * 4) + n_inner * (4096 * 8 + 2 * 512 + 16) \
        + n_upper * (32768 * 8 + 2 * 4096 + 16) + n_upper * 64
    return b"".join(topo), b"".join(bufs), mem


# --- writing ------------------------------------------------------------------------------------------------


def write_vdb(
    path: str | os.PathLike[str],
    grids: Mapping[str, np.ndarray],
    *,
    transform: Any,
    half: bool | Collection[str] = False,
    threshold: float | Mapping[str, float] = 0.0,
    compression: Compression = "none",
    grid_class: str | Mapping[str, str] = "fog volume",
    metadata: Mapping[str, Any] | None = None,
    grid_metadata: Mapping[str, Mapping[str, Any]] | None = None,
    file_uuid: uuid.UUID | None = None,
) -> list[VdbGridInfo]:
    """Write ``grids`` (name -> float array [z, y, x]) into one OpenVDB file at ``path``, atomically.

    transform:     ``VolumeTransform(origin, voxel_size)`` or any object with those attributes (a ``GridSpec``):
                   world (x, y, z) of voxel [0, 0, 0]'s min corner and the voxel edge, metres.
    half:          store values as float16: True for every grid, or a collection of grid names.
    threshold:     a voxel is active (stored) when ``|value| > threshold`` (and the stored value is not 0);
                   the rest is background 0. One number, or per grid name (missing names: 0).
    compression:   "none" or "zip".
    grid_class:    OpenVDB grid class ("fog volume", "unknown", "level set", "staggered"), or per grid name.
    metadata:      extra file-level metadata (str, bool, int, float, 3-tuples); ``creator`` is "cumuliform".
    grid_metadata: extra metadata per grid name.
    file_uuid:     the file's identity (OpenVDB's readers key caches on it); None: a random one.

    Returns what was written per grid, in the file's order (the order of ``grids``).
    """
    if not isinstance(grids, Mapping) or not grids:
        raise ValueError("grids is invalid: expected a non-empty mapping of name -> 3-D array")
    arrays = {name: _check_grid(name, a) for name, a in grids.items()}
    names = list(arrays)
    origin, size = _transform_parts(transform)
    if compression not in ("none", "zip"):
        raise ValueError(f"compression = {compression!r} is invalid: expected 'none' or 'zip'")
    if isinstance(half, (bool, np.bool_)):
        halves = {n: bool(half) for n in names}
    else:
        wanted = {half} if isinstance(half, str) else set(half)
        if wanted - set(names):
            raise ValueError(f"half names grids that are not written: {sorted(wanted - set(names))}")
        halves = {n: n in wanted for n in names}
    thresholds = _per_grid(threshold, names, "threshold", 0.0)
    for n, t in thresholds.items():
        if not (isinstance(t, (int, float, np.integer, np.floating)) and math.isfinite(t) and t >= 0):
            raise ValueError(f"threshold for {n!r} = {t!r} is invalid: expected a finite number >= 0")
    classes = _per_grid(grid_class, names, "grid_class", "fog volume")
    for n, c in classes.items():
        if c not in GRID_CLASSES:
            raise ValueError(f"grid_class for {n!r} = {c!r} is invalid: expected one of {GRID_CLASSES}")
    extra = dict(grid_metadata or {})
    if set(extra) - set(names):
        raise ValueError(f"grid_metadata names grids that are not written: {sorted(set(extra) - set(names))}")
    file_meta = {"creator": "cumuliform", **dict(metadata or {})}
    _metamap(file_meta)  # type-check before any file exists
    for n in names:
        _metamap(dict(extra.get(n, {})))

    zipped = compression == "zip"
    flags = COMPRESS_ACTIVE_MASK | (COMPRESS_ZIP if zipped else 0)
    compression_name = "zip + active values" if zipped else "active values"
    transform_bytes = _transform_bytes(origin, size)

    with atomic_output(path) as f:
        _write_header(f, file_meta, len(names), file_uuid or uuid.uuid4())
        infos = []
        for name in names:
            infos.append(_write_grid(f, name, arrays[name], halves[name], float(thresholds[name]), zipped, flags,
                                     compression_name, classes[name], transform_bytes, dict(extra.get(name, {}))))
    return infos


def _write_header(f: BinaryIO, file_meta: Mapping[str, Any], n_grids: int, file_uuid: uuid.UUID) -> None:
    f.write(struct.pack("<qIIIB", MAGIC, FILE_VERSION, *LIBRARY_VERSION, 1))  # 1: grid offsets are present
    f.write(str(file_uuid).encode("ascii"))  # 36 characters, no length
    f.write(_metamap(file_meta))
    f.write(struct.pack("<I", n_grids))


def _write_grid(f: BinaryIO, name: str, array: np.ndarray, half: bool, threshold: float, zipped: bool,
                flags: int, compression_name: str, grid_class: str, transform_bytes: bytes,
                extra: dict[str, Any]) -> VdbGridInfo:
    if half:
        if np.abs(array).max(initial=0) > FLOAT16_MAX:
            raise ValueError(f"grids[{name!r}] has values beyond float16's range (+-{FLOAT16_MAX:g}): "
                             "write it with half=False")
        stored = array.astype(np.float16).astype(np.float32)
    else:
        stored = array
    active = stored != 0
    if threshold > 0:
        active &= np.abs(stored) > threshold
    stored = np.where(active, stored, np.float32(0)) if threshold > 0 else stored
    tree = _build_tree(stored, active)
    topology, buffers, mem = _tree_bytes(tree, half, zipped)
    nz, ny, nx = array.shape
    bbox_min, bbox_max = tree.bbox if tree.bbox else ((INT32_MAX,) * 3, (INT32_MIN,) * 3)
    meta = {
        **extra,
        "name": name,
        "class": grid_class,
        "creator": "cumuliform",
        "file_bbox_min": bbox_min,
        "file_bbox_max": bbox_max,
        "file_voxel_count": tree.active,
        "file_mem_bytes": mem,
        "file_compression": compression_name,
        "is_saved_as_half_float": half,
        "cumuliform_shape": (nx, ny, nz),
    }
    head = _string(name) + _string(GRID_TYPE + (HALF_SUFFIX if half else "")) + _string("")  # no instance parent
    body = struct.pack("<I", flags) + _metamap(meta) + transform_bytes + struct.pack("<i", 1) + topology
    grid_pos = f.tell() + len(head) + 24
    block_pos = grid_pos + len(body)
    end_pos = block_pos + len(buffers)
    f.write(head + struct.pack("<3q", grid_pos, block_pos, end_pos))
    f.write(body)
    f.write(buffers)
    if f.tell() != end_pos:  # pragma: no cover - a bug here would make the file unreadable
        raise RuntimeError(f"VDB writer bug: grid {name!r} ended at {f.tell()}, expected {end_pos}")
    return VdbGridInfo(name, tree.active, len(tree.coords), tree.bbox[0] if tree.bbox else None,
                       tree.bbox[1] if tree.bbox else None, half)


# --- reading ------------------------------------------------------------------------------------------------


class _Reader:
    def __init__(self, data: bytes):
        self.buf = io.BytesIO(data)

    def take(self, n: int) -> bytes:
        b = self.buf.read(n)
        if len(b) != n:
            raise ValueError("VDB file is truncated")
        return b

    def unpack(self, fmt: str) -> tuple:
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt)))

    def string(self) -> str:
        (n,) = self.unpack("I")
        return self.take(n).decode("utf-8", errors="replace")

    def metamap(self) -> dict[str, Any]:
        (count,) = self.unpack("I")
        out: dict[str, Any] = {}
        for _ in range(count):
            name, type_name = self.string(), self.string()
            (size,) = self.unpack("I")
            raw = self.take(size)
            out[name] = _meta_value(type_name, raw)
        return out

    def values(self, count: int, half: bool, zipped: bool) -> np.ndarray:
        dtype = np.dtype("<f2" if half else "<f4")
        if count == 0 and half:
            return np.zeros(0, np.float32)
        nbytes = count * dtype.itemsize
        if zipped:
            (stored,) = self.unpack("q")
            if stored <= 0:
                if -stored != nbytes:
                    raise ValueError(f"VDB zip chunk holds {-stored} bytes, expected {nbytes}")
                raw = self.take(nbytes)
            else:
                raw = zlib.decompress(self.take(stored))
                if len(raw) != nbytes:
                    raise ValueError(f"VDB zip chunk unpacks to {len(raw)} bytes, expected {nbytes}")
        else:
            raw = self.take(nbytes)
        return np.frombuffer(raw, dtype).astype(np.float32)

    def node_values(self, size: int, value_mask: np.ndarray, flags: int, half: bool, background: float) -> np.ndarray:
        """io::readCompressedValues: all ``size`` values of a node, inactive ones reconstructed."""
        (meta,) = self.unpack("b")
        inactive0 = background if meta == NO_MASK_OR_INACTIVE_VALS else -background
        inactive1 = background
        if meta in (NO_MASK_AND_ONE_INACTIVE_VAL, MASK_AND_ONE_INACTIVE_VAL, MASK_AND_TWO_INACTIVE_VALS):
            (inactive0,) = self.unpack("f")
            if meta == MASK_AND_TWO_INACTIVE_VALS:
                (inactive1,) = self.unpack("f")
        selection = None
        if meta in (MASK_AND_NO_INACTIVE_VALS, MASK_AND_ONE_INACTIVE_VAL, MASK_AND_TWO_INACTIVE_VALS):
            selection = _unpack_mask(self.take(size // 8), size)
        zipped = bool(flags & COMPRESS_ZIP)
        if flags & COMPRESS_BLOSC:
            raise ValueError("this VDB file is Blosc-compressed: read_vdb reads uncompressed or zip files only")
        if flags & COMPRESS_ACTIVE_MASK and meta != NO_MASK_AND_ALL_VALS:
            out = np.where(selection, np.float32(inactive1), np.float32(inactive0)) if selection is not None \
                else np.full(size, inactive0, np.float32)
            out[value_mask] = self.values(int(value_mask.sum()), half, zipped)
            return out
        return self.values(size, half, zipped)


def _meta_value(type_name: str, raw: bytes) -> Any:
    simple = {"bool": "?", "int32": "i", "int64": "q", "float": "f", "double": "d",
              "vec3i": "3i", "vec3s": "3f", "vec3d": "3d"}
    if type_name == "string":
        return raw.decode("utf-8", errors="replace")
    if type_name in simple and len(raw) == struct.calcsize("<" + simple[type_name]):
        v = struct.unpack("<" + simple[type_name], raw)
        return v[0] if len(v) == 1 else tuple(v)
    return raw  # unknown type: the raw bytes


def _unpack_mask(b: bytes, size: int) -> np.ndarray:
    return np.unpackbits(np.frombuffer(b, np.uint8), bitorder="little")[:size].astype(bool)


def _offset_coords(offsets: np.ndarray, log2: int) -> np.ndarray:
    """Node-local (x, y, z) of child offsets (x-major)."""
    m = (1 << log2) - 1
    return np.stack([(offsets >> (2 * log2)) & m, (offsets >> log2) & m, offsets & m], axis=1)


def read_vdb(path: str | os.PathLike[str]) -> tuple[dict[str, VdbGrid], dict[str, Any]]:
    """The float grids of an OpenVDB file, by name, and the file-level metadata.

    Reads what ``write_vdb`` writes; other files with float 5-4-3 trees, uncompressed or zip (not Blosc).
    """
    r = _Reader(Path(path).read_bytes())
    magic, version, _major, _minor, _has_offsets = r.unpack("qIIIB")
    if magic != MAGIC:
        raise ValueError(f"{path} is not a VDB file")
    if not 222 <= version <= FILE_VERSION:
        raise ValueError(f"{path}: VDB file version {version} is not supported (222-{FILE_VERSION})")
    r.take(36)  # uuid
    file_meta = r.metamap()
    (n_grids,) = r.unpack("I")
    grids: dict[str, VdbGrid] = {}
    for _ in range(n_grids):
        unique_name, grid_type, parent = r.string(), r.string(), r.string()
        _grid_pos, _block_pos, end_pos = r.unpack("3q")
        half = grid_type.endswith(HALF_SUFFIX)
        base_type = grid_type[:-len(HALF_SUFFIX)] if half else grid_type
        if base_type != GRID_TYPE or parent:
            r.buf.seek(end_pos)  # not a float 5-4-3 grid (or an instance): skip it
            continue
        (flags,) = r.unpack("I")
        meta = r.metamap()
        map_type = r.string()
        if map_type in ("UniformScaleTranslateMap", "ScaleTranslateMap"):
            doubles = r.unpack("18d")
            translation, scale = doubles[0:3], doubles[3:6]
        elif map_type in ("UniformScaleMap", "ScaleMap"):
            translation, scale = (0.0, 0.0, 0.0), r.unpack("15d")[0:3]
        elif map_type == "TranslationMap":
            translation, scale = r.unpack("3d"), (1.0, 1.0, 1.0)
        else:
            raise ValueError(f"{path}: transform {map_type} is not supported by read_vdb")
        grid = _read_tree(r, flags, half)
        grid.name = unique_name.split("\x1e")[0]
        grid.grid_type, grid.metadata = base_type, meta
        grid.scale, grid.translation, grid.map_type = tuple(scale), tuple(translation), map_type
        grids[unique_name] = grid
        r.buf.seek(end_pos)
    return grids, file_meta


def _read_tree(r: _Reader, flags: int, half: bool) -> VdbGrid:
    (buffer_count,) = r.unpack("i")
    if buffer_count != 1:
        raise ValueError(f"VDB tree with {buffer_count} buffers is not supported")
    background, n_tiles, n_children = r.unpack("fII")
    tiles: list[tuple[tuple[int, int, int], int, float, bool]] = []
    for _ in range(n_tiles):
        x, y, z, value, on = r.unpack("3if?")
        tiles.append(((x, y, z), 1 << UPPER_TOTAL, value, on))
    uppers: list[tuple[tuple[int, int, int], list[tuple[int, int, int]]]] = []
    leaf_masks: dict[tuple[int, int, int], np.ndarray] = {}
    for _ in range(n_children):
        origin = r.unpack("3i")
        leaf_order: list[tuple[int, int, int]] = []
        _read_internal(r, np.array(origin, np.int64), LOG2_UPPER, UPPER_TOTAL, flags, half, background, tiles,
                       leaf_order, leaf_masks)
        uppers.append((origin, leaf_order))
    # buffers follow OpenVDB's in-memory order: root children sorted by origin, each depth-first by offset
    # (which is also the topology's order inside a root child)
    leaves: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}
    for _, leaf_order in sorted(uppers, key=lambda u: u[0]):
        for o in leaf_order:
            mask = _unpack_mask(r.take(64), 512)
            if (mask != leaf_masks[o]).any():
                raise ValueError(f"VDB leaf {o}: buffer value mask differs from the topology's")
            values = r.node_values(512, mask, flags, half, background)
            leaves[o] = (values.reshape(8, 8, 8), mask.reshape(8, 8, 8))
    return VdbGrid(name="", grid_type="", half=half, background=float(background), metadata={},
                   scale=(1.0, 1.0, 1.0), translation=(0.0, 0.0, 0.0), map_type="", leaves=leaves, tiles=tiles)


def _read_internal(r: _Reader, origin: np.ndarray, log2: int, total: int, flags: int, half: bool,
                   background: float, tiles: list, leaf_order: list, leaf_masks: dict) -> None:
    size = 1 << (3 * log2)
    child_mask = _unpack_mask(r.take(size // 8), size)
    value_mask = _unpack_mask(r.take(size // 8), size)
    values = r.node_values(size, value_mask, flags, half, background)
    child_total = total - log2
    width = 1 << child_total
    tile_offsets = np.nonzero(~child_mask & ((values != background) | value_mask))[0]
    for off, xyz in zip(tile_offsets, _offset_coords(tile_offsets, log2)):
        tiles.append((tuple(int(c) for c in origin + xyz * width), width, float(values[off]), bool(value_mask[off])))
    child_offsets = np.nonzero(child_mask)[0]
    for xyz in _offset_coords(child_offsets, log2):
        child_origin = origin + xyz * width
        if child_total == LEAF_TOTAL:
            key = tuple(int(c) for c in child_origin)
            leaf_masks[key] = _unpack_mask(r.take(64), 512)
            leaf_order.append(key)
        else:
            _read_internal(r, child_origin, LOG2_INNER, child_total, flags, half, background, tiles,
                           leaf_order, leaf_masks)
