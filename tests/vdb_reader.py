"""A reader of the OpenVDB files cumuliform writes (and other uncompressed or zip-compressed float and vec3s 5-4-3
grids, tiles included; not Blosc), in pure NumPy: for the tests' round trips. The reference reader is OpenVDB itself
(``vdb_reference_check.py``, run with Debian's pyopenvdb)."""

from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cumuliform.export.vdb import (
    COMPRESS_ACTIVE_MASK, COMPRESS_BLOSC, COMPRESS_ZIP, FILE_VERSION, GRID_TYPE, HALF_SUFFIX, LEAF_TOTAL, LOG2_INNER,
    VEC3_GRID_TYPE,
    LOG2_UPPER, MAGIC, MASK_AND_NO_INACTIVE_VALS, MASK_AND_ONE_INACTIVE_VAL,
    MASK_AND_TWO_INACTIVE_VALS, NO_MASK_AND_ALL_VALS, NO_MASK_AND_ONE_INACTIVE_VAL,
    NO_MASK_OR_INACTIVE_VALS, UPPER_TOTAL,
)


@dataclass
class VdbGrid:
    """One grid as ``read_vdb`` found it."""

    name: str
    grid_type: str
    half: bool
    background: Any  # a float, or (3,) for a vector grid
    metadata: dict[str, Any]
    scale: tuple[float, float, float]        # index -> world: world = ijk * scale + translation
    translation: tuple[float, float, float]
    map_type: str
    leaves: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = field(repr=False)
    """leaf origin (x, y, z) -> (values (8, 8, 8) float32 [x, y, z] (8, 8, 8, 3) for vectors, active (8, 8, 8))"""
    tiles: list[tuple[tuple[int, int, int], int, float, bool]] = field(repr=False)
    """(origin (x, y, z), width in voxels, value, active) of every tile"""

    @property
    def active_voxels(self) -> int:
        return (sum(int(a.sum()) for _, a in self.leaves.values())
                + sum(w ** 3 for _, w, _, on in self.tiles if on))

    @property
    def components(self) -> int:
        return int(np.size(self.background))

    def dense(self, shape: tuple[int, int, int] | None = None) -> np.ndarray:
        """The values over index [0, shape) as a float32 ``[z, y, x]`` array (``[z, y, x, 3]`` for a vector grid);
        ``shape`` (nz, ny, nx) defaults to the ``cumuliform_shape`` metadata, else to just past the highest
        leaf."""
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
        tail = (3,) if self.components == 3 else ()
        out = np.empty((nx, ny, nz, *tail), np.float32)
        out[...] = self.background
        for (x0, y0, z0), w, value, _ in self.tiles:
            out[max(x0, 0):max(x0 + w, 0), max(y0, 0):max(y0 + w, 0), max(z0, 0):max(z0 + w, 0)] = value
        for (x0, y0, z0), (values, _) in self.leaves.items():
            if x0 >= nx or y0 >= ny or z0 >= nz or x0 + 8 <= 0 or y0 + 8 <= 0 or z0 + 8 <= 0:
                continue
            sx, sy, sz = max(-x0, 0), max(-y0, 0), max(-z0, 0)
            ex, ey, ez = min(8, nx - x0), min(8, ny - y0), min(8, nz - z0)
            out[x0 + sx:x0 + ex, y0 + sy:y0 + ey, z0 + sz:z0 + ez] = values[sx:ex, sy:ey, sz:ez]
        return np.ascontiguousarray(np.swapaxes(out, 0, 2))

    def index_to_world(self, ijk: Any) -> np.ndarray:
        """World (x, y, z) of index coordinates (x, y, z): voxel centres at integers."""
        return np.asarray(ijk, np.float64) * np.array(self.scale) + np.array(self.translation)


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

    def values(self, count: int, half: bool, zipped: bool, components: int = 1) -> np.ndarray:
        dtype = np.dtype("<f2" if half else "<f4")
        tail = (components,) if components > 1 else ()
        if count == 0 and half:
            return np.zeros((0, *tail), np.float32)
        nbytes = count * components * dtype.itemsize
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
        return np.frombuffer(raw, dtype).astype(np.float32).reshape(count, *tail)

    def node_values(self, size: int, value_mask: np.ndarray, flags: int, half: bool, background: Any) -> np.ndarray:
        """io::readCompressedValues: all ``size`` values of a node, inactive ones reconstructed."""
        components = int(np.size(background))
        tail = (components,) if components > 1 else ()
        (meta,) = self.unpack("b")
        inactive0 = background if meta == NO_MASK_OR_INACTIVE_VALS else -np.asarray(background)
        inactive1 = background
        if meta in (NO_MASK_AND_ONE_INACTIVE_VAL, MASK_AND_ONE_INACTIVE_VAL, MASK_AND_TWO_INACTIVE_VALS):
            inactive0 = np.array(self.unpack(f"{components}f"), np.float32).reshape(tail)
            if meta == MASK_AND_TWO_INACTIVE_VALS:
                inactive1 = np.array(self.unpack(f"{components}f"), np.float32).reshape(tail)
        selection = None
        if meta in (MASK_AND_NO_INACTIVE_VALS, MASK_AND_ONE_INACTIVE_VAL, MASK_AND_TWO_INACTIVE_VALS):
            selection = _unpack_mask(self.take(size // 8), size)
        zipped = bool(flags & COMPRESS_ZIP)
        if flags & COMPRESS_BLOSC:
            raise ValueError("this VDB file is Blosc-compressed: read_vdb reads uncompressed or zip files only")
        if flags & COMPRESS_ACTIVE_MASK and meta != NO_MASK_AND_ALL_VALS:
            out = np.empty((size, *tail), np.float32)
            out[...] = inactive0
            if selection is not None:
                out[selection] = inactive1
            out[value_mask] = self.values(int(value_mask.sum()), half, zipped, components)
            return out
        return self.values(size, half, zipped, components)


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
    """The float and vec3s grids of an OpenVDB file, by name, and the file-level metadata.

    Reads what ``write_vdb`` writes; other files with float or vec3s 5-4-3 trees, uncompressed or zip (not
    Blosc).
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
        if base_type not in (GRID_TYPE, VEC3_GRID_TYPE) or parent:
            r.buf.seek(end_pos)  # not a float or vec3s 5-4-3 grid (or an instance): skip it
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
        grid = _read_tree(r, flags, half, 3 if base_type == VEC3_GRID_TYPE else 1)
        grid.name = unique_name.split("\x1e")[0]
        grid.grid_type, grid.metadata = base_type, meta
        grid.scale, grid.translation, grid.map_type = tuple(scale), tuple(translation), map_type
        grids[unique_name] = grid
        r.buf.seek(end_pos)
    return grids, file_meta


def _read_tree(r: _Reader, flags: int, half: bool, components: int) -> VdbGrid:
    (buffer_count,) = r.unpack("i")
    if buffer_count != 1:
        raise ValueError(f"VDB tree with {buffer_count} buffers is not supported")
    background = r.unpack(f"{components}f")
    background = background[0] if components == 1 else np.array(background, np.float32)
    n_tiles, n_children = r.unpack("II")
    tiles: list[tuple[tuple[int, int, int], int, Any, bool]] = []
    for _ in range(n_tiles):
        *xyz, = r.unpack("3i")
        value = r.unpack(f"{components}f")
        (on,) = r.unpack("?")
        tiles.append((tuple(xyz), 1 << UPPER_TOTAL, value[0] if components == 1 else np.array(value), on))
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
            leaves[o] = (values.reshape(8, 8, 8, *values.shape[1:]), mask.reshape(8, 8, 8))
    return VdbGrid(name="", grid_type="", half=half, background=background if components == 3 else float(background),
                   metadata={},
                   scale=(1.0, 1.0, 1.0), translation=(0.0, 0.0, 0.0), map_type="", leaves=leaves, tiles=tiles)


def _read_internal(r: _Reader, origin: np.ndarray, log2: int, total: int, flags: int, half: bool,
                   background: float, tiles: list, leaf_order: list, leaf_masks: dict) -> None:
    size = 1 << (3 * log2)
    child_mask = _unpack_mask(r.take(size // 8), size)
    value_mask = _unpack_mask(r.take(size // 8), size)
    values = r.node_values(size, value_mask, flags, half, background)
    child_total = total - log2
    width = 1 << child_total
    differs = values != background
    differs = differs.any(axis=1) if differs.ndim == 2 else differs
    tile_offsets = np.nonzero(~child_mask & (differs | value_mask))[0]
    for off, xyz in zip(tile_offsets, _offset_coords(tile_offsets, log2)):
        value = values[off] if values.ndim == 2 else float(values[off])
        tiles.append((tuple(int(c) for c in origin + xyz * width), width, value, bool(value_mask[off])))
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
