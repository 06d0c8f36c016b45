"""OpenVDB (``.vdb``) files of voxel grids: a small writer (and a reader of what it writes), in pure numpy.

No pip-installable OpenVDB writer exists, so this module writes the file format itself; it is checked against
the reference library (OpenVDB 10, ``pyopenvdb`` and ``vdb_print``) by ``tests/test_export_vdb.py``. See
``docs/openvdb.md`` for loading the files in Blender and Houdini.

What is written
---------------
* One file holds one or more **float grids** (``{"density": array, "temperature": array, ...}``), each a
  3-D array indexed ``[z, y, x]`` like every cumuliform volume (``GridSpec.shape`` is ``(nz, ny, nx)``),
  stored as float32 (or float16 with ``half=True``), and **vector grids** (``{"vel": array}`` of shape
  ``(nz, ny, nx, 3)``, x, y, z components): OpenVDB's ``Tree_vec3s_5_4_3``, three float32 (or float16) per voxel.
* **Placement**: all grids of a file share one ``cumuliform.grid.GridSpec``. ``origin`` is the world
  ``(x, y, z)`` of the **min corner** of voxel ``[0, 0, 0]``, metres; ``voxel_size`` an edge in metres. Array
  element ``[k, j, i]`` becomes the VDB voxel at index coordinate ``(i, j, k)`` (OpenVDB's ijk are x, y, z), and
  the VDB index-to-world map is ``world = ijk * voxel_size + origin + voxel_size / 2``: OpenVDB puts voxel
  *centres* at integer ijk, so voxel ``(i, j, k)``'s centre is at ``origin + ((i, j, k) + 0.5) * voxel_size``,
  exactly what ``GridSpec.voxel_centres`` says (a ``UniformScaleTranslateMap``). Axes are cumuliform's world
  axes, z up.
* **Sparse**: the standard OpenVDB tree (``Tree_float_5_4_3``: root -> 32^3 internal -> 16^3 internal -> 8^3
  leaves). Background value 0. A voxel is **active** when its stored value is not 0 and ``|value| >
  threshold`` (default ``threshold=0``: every non-zero voxel; for a vector its length); voxels at or under the
  threshold are written as
  inactive background 0, so nothing is lost at the default. Only 8^3 leaves holding an active voxel are
  written, and only their active values (OpenVDB's own "active mask" compression: per node the flag
  ``NO_MASK_OR_INACTIVE_VALS``, as every fog volume OpenVDB writes). No tiles.
* **Grid class** "fog volume" (metadata ``class``; ``grid_class=`` changes it per grid), with the metadata
  OpenVDB's own writer adds (``name``, ``file_bbox_min``/``file_bbox_max``, ``file_voxel_count``,
  ``file_mem_bytes`` (an estimate of OpenVDB's in-memory size), ``file_compression``,
  ``is_saved_as_half_float``), plus ``creator`` and ``cumuliform_shape`` (the array's ``(nx, ny, nz)``, for
  readers that want the dense array back). File metadata: ``creator: cumuliform``. The file's UUID is random unless ``file_uuid`` is given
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

The tests read the files back with their own small reader and with OpenVDB itself.
"""

from __future__ import annotations

import math
import os
import struct
import uuid
import zlib
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np
from numba import njit, prange

from cumuliform.atomic import atomic_output, save_json
from cumuliform.export.base import Frame, FrameSizes, Output, OutputError, OutputOption
from cumuliform.export.dcc import SCENE_FILE, frame_metadata, scene_description
from cumuliform.grid import GridSpec

__all__ = [
    "DEFAULT_PATTERN",
    "pad_velocity",
    "GRID_TYPE",
    "VDB_GRIDS",
    "VEC3_GRID_TYPE",
    "VdbOutput",
    "VdbGridInfo",
    "read_vdb_metadata",
    "write_vdb",
]

# --- format constants (OpenVDB io) --------------------------------------------------------------------------

MAGIC = 0x56444220  # " BDV" read as a little-endian int64
FILE_VERSION = 224  # OPENVDB_FILE_VERSION_MULTIPASS_IO: current since OpenVDB 3
LIBRARY_VERSION = (10, 0)
GRID_TYPE = "Tree_float_5_4_3"
VEC3_GRID_TYPE = "Tree_vec3s_5_4_3"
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
class VdbGridInfo:
    """What ``write_vdb`` wrote for one grid."""

    name: str
    active_voxels: int
    leaf_count: int
    bbox_min: tuple[int, int, int] | None  # index (x, y, z) of the active voxels' bounding box; None when empty
    bbox_max: tuple[int, int, int] | None
    half: bool


# --- checking the arguments ---------------------------------------------------------------------------------


def _grid_parts(grid: GridSpec, arrays: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(grid, GridSpec):
        raise ValueError(f"grid {grid!r} is invalid: expected a cumuliform.grid.GridSpec")
    for name, array in arrays.items():
        if any(n > m for n, m in zip(array.shape[:3], grid.shape)):
            raise ValueError(f"grid {name!r} has shape {array.shape[:3]}, larger than the GridSpec's {grid.shape} "
                             "(nz, ny, nx)")
    return grid.origin.copy(), np.full(3, grid.voxel_size)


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
    if a.ndim not in (3, 4) or (a.ndim == 4 and a.shape[3] != 3) or min(a.shape[:3], default=0) < 1:
        raise ValueError(f"grids[{name!r}] has shape {a.shape}: expected a 3-D array [z, y, x] (a float grid) or "
                         "[z, y, x, 3] (a vector grid) of at least one voxel")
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
    inverse = 1.0 / size
    parts = [translation, size, np.abs(size), inverse, inverse * inverse, inverse / 2]
    return _string("UniformScaleTranslateMap") + np.concatenate(parts).astype("<f8").tobytes()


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
    """Cut a [z, y, x] grid (or [z, y, x, 3] vector grid) into 8^3 leaves; keep those with an active voxel, in
    tree order."""
    nz, ny, nx = active.shape
    tail = stored.shape[3:]  # () for a float grid, (3,) for a vector grid
    bz, by, bx = -(-nz // 8), -(-ny // 8), -(-nx // 8)
    if (bz * 8, by * 8, bx * 8) == active.shape:
        vals, on = stored, active
    else:  # pad to whole leaves
        vals = np.zeros((bz * 8, by * 8, bx * 8, *tail), np.float32)
        vals[:nz, :ny, :nx] = stored
        on = np.zeros((bz * 8, by * 8, bx * 8), bool)
        on[:nz, :ny, :nx] = active
    on6 = on.reshape(bz, 8, by, 8, bx, 8)
    iz, iy, ix = np.nonzero(on6.any(axis=(1, 3, 5)))
    # tree order: root children by (x, y, z) origin; inside a node, children by offset (x-major)
    order = np.lexsort((iz & 15, iy & 15, ix & 15, (iz >> 4) & 31, (iy >> 4) & 31, (ix >> 4) & 31,
                        iz >> 9, iy >> 9, ix >> 9))
    ix, iy, iz = ix[order], iy[order], iz[order]
    # a leaf's 512 values are x-major, z fastest (LeafNode::coordToOffset): [z, y, x] blocks -> [x, y, z]
    leaf_mask = on6[iz, :, iy, :, ix, :].transpose(0, 3, 2, 1).reshape(-1, 512)
    blocks = vals.reshape(bz, 8, by, 8, bx, 8, *tail)[iz, :, iy, :, ix, :]
    leaf_vals = blocks.transpose(0, 3, 2, 1, *range(4, 4 + len(tail))).reshape(-1, 512, *tail)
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


def _tree_bytes(tree: _Tree, half: bool, zipped: bool, components: int) -> tuple[bytes, bytes, int]:
    """(topology, buffers, estimated memory) of a tree of ``components`` floats per voxel (1: float, 3: vec3s), as
    Tree::writeTopology / writeBuffers write them."""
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
    topo = [bytes(4 * components), struct.pack("<II", 0, n_upper)]  # background (zero), tiles, children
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
    size = (2 if half else 4) * components
    ends = (np.cumsum(tree.counts) * size).tolist()
    masks = tree.masks.tobytes()
    flag = bytes([NO_MASK_OR_INACTIVE_VALS])
    bufs = []
    start = 0
    for q, end in enumerate(ends):  # per leaf: value mask, flag, active values
        bufs += [masks[64 * q:64 * q + 64], flag, _chunk(data[start:end], zipped)]
        start = end
    # OpenVDB's memUsage, roughly: leaf = mask + origin + buffer; internal = value/child table + two masks
    mem = 128 + n * (64 + 12 + 16 + 512 * 4 * components) + n_inner * (4096 * 8 + 2 * 512 + 16) \
        + n_upper * (32768 * 8 + 2 * 4096 + 16) + n_upper * 64
    return b"".join(topo), b"".join(bufs), mem


# --- writing ------------------------------------------------------------------------------------------------


def write_vdb(
    path: str | os.PathLike[str],
    grids: Mapping[str, np.ndarray],
    *,
    grid: GridSpec,
    half: bool | Collection[str] = False,
    threshold: float | Mapping[str, float] = 0.0,
    compression: Compression = "none",
    grid_class: str | Mapping[str, str] = "fog volume",
    metadata: Mapping[str, Any] | None = None,
    grid_metadata: Mapping[str, Mapping[str, Any]] | None = None,
    file_uuid: uuid.UUID | None = None,
) -> list[VdbGridInfo]:
    """Write ``grids`` (name -> float array [z, y, x]) into one OpenVDB file at ``path``, atomically.

    grid:          where the voxels are (``cumuliform.grid.GridSpec``): world (x, y, z) of voxel [0, 0, 0]'s min
                   corner and the voxel edge, metres; every array starts at its voxel [0, 0, 0] and fits inside it.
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
    origin, size = _grid_parts(grid, arrays)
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
    vector = stored.ndim == 4
    active = (stored != 0).any(axis=3) if vector else stored != 0
    if threshold > 0:
        active &= (np.sqrt((stored.astype(np.float64) ** 2).sum(axis=3)) if vector else np.abs(stored)) > threshold
        stored = np.where(active[..., None] if vector else active, stored, np.float32(0))
    tree = _build_tree(stored, active)
    topology, buffers, mem = _tree_bytes(tree, half, zipped, 3 if vector else 1)
    nz, ny, nx = array.shape[:3]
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
    grid_type = (VEC3_GRID_TYPE if vector else GRID_TYPE) + (HALF_SUFFIX if half else "")
    head = _string(name) + _string(grid_type) + _string("")  # no instance parent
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


# --- reading a file's own metadata -------------------------------------------------------------------------

_META_TYPES = {"string": None, "bool": "<B", "int32": "<i", "int64": "<q", "float": "<f", "double": "<d",
               "vec3i": "<3i", "vec3s": "<3f", "vec3d": "<3d"}


def read_vdb_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The file-level metadata of an OpenVDB file (the map after the header; no grid is read): what a run's
    frames carry for the tools that rebuild their scene (``cumuliform.export.dcc``). ValueError for a file that
    is not OpenVDB or holds a metadata type outside OpenVDB's basic ones."""
    with open(path, "rb") as f:
        head = f.read(21)
        if len(head) < 21 or struct.unpack_from("<q", head)[0] != MAGIC:
            raise ValueError(f"{path}: not an OpenVDB file")
        version, _, _, has_offsets = struct.unpack_from("<IIIB", head, 8)
        if version < 222:
            raise ValueError(f"{path}: OpenVDB file version {version} is older than this reader knows (222)")
        f.read(36)  # the UUID

        def take(n: int) -> bytes:
            data = f.read(n)
            if len(data) != n:
                raise ValueError(f"{path}: OpenVDB file ends inside its metadata")
            return data

        def string() -> str:
            (n,) = struct.unpack("<I", take(4))
            return take(n).decode("utf-8")

        (count,) = struct.unpack("<I", take(4))
        out: dict[str, Any] = {}
        for _ in range(count):
            name, type_name = string(), string()
            (size,) = struct.unpack("<I", take(4))
            raw = take(size)
            if type_name not in _META_TYPES:
                raise ValueError(f"{path}: metadata {name!r} has type {type_name!r}, which this reader does not know")
            fmt = _META_TYPES[type_name]
            if fmt is None:
                out[name] = raw.decode("utf-8")
            else:
                value = struct.unpack(fmt, raw)
                out[name] = bool(value[0]) if type_name == "bool" else (value[0] if len(value) == 1 else value)
    return out


# --- as an output of a run ----------------------------------------------------------------------------------

VDB_GRIDS = ("density", "level", "temperature", "velocity")
"""Grids a run's OpenVDB files may hold: cloud water (kg/kg); the cloud-water-weighted mean recursion level and
temperature (K) of each voxel; and its cloud-water-weighted mean particle velocity (m/s, a vector grid)."""

GRID_NAMES = {"density": "density", "level": "level", "temperature": "temperature", "velocity": "vel"}
"""The name each grid has in the files: ``vel`` is what Houdini, Blender and Karma look for."""

DEFAULT_PATTERN = "vdb/cloud.{step:04d}.vdb"
"""Where a run's frames go, under exports/: ``NAME.####.vdb`` with the simulation step as the frame number, the
sequence DCCs expect (Blender, Houdini's ``$F4``). ``density_{step:05d}.vdb`` gives the names of cumuliform 0.1."""


def _grid_list(text: str) -> tuple[str, ...]:
    names = [g.strip() for g in text.split(",") if g.strip()]
    unknown = [g for g in names if g not in VDB_GRIDS]
    if unknown:
        raise OutputError(f"--vdb-grids {text!r}: expected a comma list of {', '.join(VDB_GRIDS)}")
    return tuple(dict.fromkeys(["density", *names]))


def check_pattern(text: str) -> str:
    """A file-name pattern for a run's frames: a relative path ending in ``.vdb`` with one ``{step}`` field (a
    format spec such as ``{step:04d}`` pads it) and no digits touching it or after it, so every DCC reads the step
    as the frame number of a sequence. OutputError, in one line, otherwise."""
    import string

    def refuse(problem: str) -> OutputError:
        return OutputError(f"--vdb-pattern {text!r}: {problem}; e.g. {DEFAULT_PATTERN!r}")

    try:
        fields = list(string.Formatter().parse(text))
    except ValueError as error:
        raise refuse(str(error)) from None
    names = [name for _, name, _, _ in fields if name is not None]
    if names != ["step"]:
        raise refuse("it must hold exactly one field, {step}")
    try:
        example = text.format(step=123)
    except (ValueError, TypeError) as error:
        raise refuse(f"the step's format: {error}") from None
    at = next(i for i, (_, name, _, _) in enumerate(fields) if name is not None)
    before, after = fields[at][0], "".join(literal for literal, *_ in fields[at + 1:])
    if not example.endswith(".vdb"):
        raise refuse("it must end in .vdb")
    if before[-1:].isdigit() or any(c.isdigit() for c in after):
        raise refuse("no digits may touch the step or follow it (DCCs read the last number as the frame)")
    if Path(example).is_absolute() or ".." in Path(example).parts or "\\" in text:
        raise refuse("it must be a path inside exports/ (relative, no '..', '/' between folders)")
    if text.format(step=7) == text.format(step=8):
        raise refuse("the step must show in the name")
    return text


class VdbOutput(Output):
    """One OpenVDB file per frame, the density grid (and extra grids), for Blender, Houdini and game engines; at
    the end, ``exports/scene.json``: the sequence, its frame rate, and each frame's camera and sun, for the tools
    that rebuild the scene around it (the Blender add-on, the USD stage)."""

    name = "vdb"
    help = ("OpenVDB fog volume per frame, exports/vdb/cloud.SSSS.vdb (S: the step; cloud water, kg/kg; metres, "
            "z up) and exports/scene.json (frames, fps, camera, sun)")
    options = (
        OutputOption("grids", "--vdb-grids", "extra OpenVDB grids beside density: level (mean recursion level), "
                     "temperature (K), velocity (a vec3s grid 'vel', m/s, for motion blur)", ("density",),
                     _grid_list),
        OutputOption("half", "--half", "store OpenVDB grids as half floats", False),
        OutputOption("zip", "--vdb-zip", "compress OpenVDB leaves with zlib (smaller, slower to write)", False),
        OutputOption("pattern", "--vdb-pattern", "OpenVDB file names under exports/, with one {step} field "
                     f"(default {DEFAULT_PATTERN})", DEFAULT_PATTERN,
                     check_pattern),
    )
    bytes_per_voxel = 8  # the writer's copy of a grid, and its sparse tree
    file_bytes_per_voxel = 4
    VELOCITY_BYTES_PER_PARTICLE = 48
    """The velocity field (12 bytes a particle), a neighbouring step's positions and this step's particles'
    positions at both neighbours (``CloudMapper._velocity``)."""
    VELOCITY_BYTES_PER_VOXEL = 52
    """The means (12 bytes a voxel), the padded vel grid (12) and its writer's copy (12), and the padding's box
    sums (16: ``pad_velocity``)."""

    def check(self) -> None:
        grids = tuple(self.values["grids"])
        if "density" not in grids or any(g not in VDB_GRIDS for g in grids):
            raise OutputError(f"vdb grids {list(grids)!r}: expected density plus any of {', '.join(VDB_GRIDS[1:])}")
        self.values["grids"] = grids
        check_pattern(self.values["pattern"])

    def memory(self, sizes: FrameSizes) -> int:
        need = super().memory(sizes)
        if "velocity" in self.values["grids"]:
            need += self.VELOCITY_BYTES_PER_PARTICLE * sizes.particles + self.VELOCITY_BYTES_PER_VOXEL * sizes.voxels
        return need

    def file_bytes(self, sizes: FrameSizes) -> int:
        return super().file_bytes(sizes) * (4 if "velocity" in self.values["grids"] else 1)

    def files(self, step: int) -> list[str]:
        return [f"exports/{self.values['pattern'].format(step=step)}"]

    def run_files(self) -> list[str]:
        return [SCENE_FILE]

    def write(self, frame: Frame, folder: Path) -> None:
        cloud = frame.cloud
        wanted = self.values["grids"]
        grids = {"density": frame.density()}
        if "level" in wanted:
            grids["level"] = frame.mean(cloud.level.astype(np.float32))
        if "temperature" in wanted:
            grids["temperature"] = frame.mean(cloud.temperature)
        if "velocity" in wanted:
            velocity = cloud.field("velocity")
            mean = np.stack([frame.mean(np.ascontiguousarray(velocity[:, axis])) for axis in range(3)], axis=-1)
            speed = float(np.sqrt((mean.astype(np.float64) ** 2).sum(axis=-1)).max(initial=0.0))
            reach = min(VELOCITY_PAD_MAX_VOXELS, max(1, math.ceil(speed * cloud.dt_s / frame.grid.voxel_size)))
            grids["vel"] = pad_velocity(mean, grids["density"], reach)
        write_vdb(folder / self.files(cloud.step)[0], grids, grid=frame.grid, half=self.values["half"],
                  compression="zip" if self.values["zip"] else "none",
                  grid_class={"vel": "unknown"} if "vel" in grids else "fog volume",
                  metadata=frame_metadata(frame),
                  grid_metadata={"vel": VELOCITY_METADATA} if "vel" in grids else None,
                  file_uuid=uuid.uuid5(uuid.NAMESPACE_URL, f"cumuliform:{frame.run_id}:{cloud.step}"))

    def finish(self, steps: Sequence[int], folder: Path, fps: int) -> None:
        frames = [(step, file, read_vdb_metadata(folder / file)) for step in steps for file in self.files(step)]
        grids = [GRID_NAMES[g] for g in VDB_GRIDS if g in self.values["grids"]]  # as each file holds them
        scene = scene_description(frames, fps, grids, self.values["half"])
        save_json(scene, folder / SCENE_FILE)


VELOCITY_PAD_MAX_VOXELS = 8
"""The farthest the vel grid reaches beyond the cloud (``pad_velocity``)."""

VELOCITY_METADATA = {"vector_type": "contravariant relative", "unit": "m/s"}
"""The vel grid's metadata: OpenVDB's vector type of a displacement-like vector (what Houdini gives velocity), and
its unit, metres per second of simulated time."""


def pad_velocity(velocity: np.ndarray, density: np.ndarray, reach: int) -> np.ndarray:
    """The vel grid as renderers need it: ``velocity`` (nz, ny, nx, 3) where there is cloud (``density`` > 0), and
    in the clear voxels within ``reach`` voxels of moving cloud (a cube) the density-weighted mean velocity of the
    cloud around them; 0 farther away. Only the box around the moving cloud is computed (at the end of a run most
    copies have played the primitive to its end and stand still).

    Why: Cycles, Karma and Arnold blur a volume by looking its density up upstream, at x - t v(x) (semi-Lagrangian
    advection, Kim and Ko 2007): where v is 0, just outside the cloud, the cloud cannot smear outward, so a vel
    grid that ends with the cloud blurs only its inside (measured with Blender 3.4 and 4.5). The run pads by the
    distance its fastest voxel moves in one step (1 to ``VELOCITY_PAD_MAX_VOXELS`` voxels): enough for a shutter of
    one frame when every step is a frame."""
    out = np.zeros(velocity.shape, np.float32)
    moving = np.any(velocity != 0, axis=-1) & (density > 0)
    out[moving] = velocity[moving]
    occupied = [np.flatnonzero(np.any(moving, axis=axes)) for axes in ((1, 2), (0, 2), (0, 1))]
    if any(o.size == 0 for o in occupied):
        return out
    # only clear voxels within reach of moving cloud get a velocity, from windows reaching as far again
    box = tuple(slice(max(o[0] - 2 * reach, 0), o[-1] + 2 * reach + 1) for o in occupied)
    weight = np.ascontiguousarray(density[box], np.float32)
    total = _box_sum(weight, reach)
    cloud = weight > 0
    near = (total > 0) & ~cloud
    for axis in range(3):
        component = np.ascontiguousarray(velocity[box + (axis,)], np.float32)
        spread = _box_sum(weight * component, reach)
        out[box + (axis,)] = np.where(cloud, component,
                                      np.divide(spread, total, out=np.zeros_like(total), where=near))
    return out


@njit(cache=True, parallel=True)
def _box_sum(values, reach):
    """Sum of ``values`` (nz, ny, nx) over the cube of half-width ``reach`` voxels around each voxel (zero outside
    the grid): three running sums, x, y, then z, each line in float64 and in order (the same bits on any number
    of threads)."""
    nz, ny, nx = values.shape
    a = np.empty_like(values)
    b = np.empty_like(values)
    for k in prange(nz):
        for j in range(ny):
            _running_box(values[k, j, :], reach, a[k, j, :])
    for k in prange(nz):
        for i in range(nx):
            _running_box(a[k, :, i], reach, b[k, :, i])
    for j in prange(ny):
        for i in range(nx):
            _running_box(b[:, j, i], reach, a[:, j, i])
    return a


@njit(cache=True)
def _running_box(line, reach, out):
    n = line.shape[0]
    total = 0.0
    for i in range(min(reach, n)):
        total += line[i]
    for i in range(n):
        if i + reach < n:
            total += line[i + reach]
        if i - reach - 1 >= 0:
            total -= line[i - reach - 1]
        out[i] = total
