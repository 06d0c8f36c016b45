"""Check a .vdb file against expected arrays with the reference OpenVDB library (pyopenvdb).

Run by Debian's interpreter, which owns pyopenvdb (not by cumuliform's venv):

    /usr/bin/python3 tests/vdb_reference_check.py FILE.vdb EXPECTED.npz

EXPECTED.npz holds ``spec`` (a JSON string: ``{"grids": [names...], "ijk": [[i, j, k], ...]}``), and per grid
``NAME`` the array ``values/NAME`` (float32 [z, y, x], or [z, y, x, 3] for a vector grid: the values the file must
hold exactly) and, where the grid was stored as float16, ``original/NAME`` (the float32 values before rounding).

Prints one JSON object: what OpenVDB read (grid names, class, half flag, metadata, active voxel count,
active bounding box, voxel size, index-to-world of the ``ijk`` points, leaf count) and how the values compare
with the expected ones (voxels that differ, whether the set of active voxels is exactly the non-zero ones,
accessor spot checks). The pytest asserts on it; this script only measures. Exit status 0 unless the script
itself fails (an unreadable file is reported as "error").
"""

import json
import sys

import numpy as np
import pyopenvdb as vdb


def _plain(value):
    """Metadata value -> JSON-able."""
    if isinstance(value, (bool, int, float, str)) or value is None:
        return value
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def check_grid(grid, expected, original, ijk_points):
    nz, ny, nx = expected.shape[:3]
    tail = expected.shape[3:]  # (3,) for a vector grid
    out = {
        "name": grid.name,
        "value_type": grid.valueTypeName,
        "class": str(grid.gridClass),
        "half": bool(grid.saveFloatAsHalf),
        "background": np.asarray(grid.background, np.float64).tolist(),
        "metadata": {k: _plain(grid[k]) for k in grid.metadata.keys()},
        "active_voxel_count": int(grid.activeVoxelCount()),
        "leaf_count": int(grid.leafCount()),
        "tree_depth": int(grid.treeDepth),
        "node_log2_dims": list(grid.nodeLog2Dims()),
        "voxel_size": list(grid.transform.voxelSize()),
        "transform_type": str(grid.transform.typeName),
        "index_to_world": [list(grid.transform.indexToWorld(tuple(int(c) for c in p))) for p in ijk_points],
        "expected_active": int(np.count_nonzero(_nonzero(expected))),
        "vector_type": str(getattr(grid, "vectorType", "")) if tail else None,
    }
    bmin, bmax = grid.evalActiveVoxelBoundingBox()
    out["bbox"] = [list(bmin), list(bmax)]
    nonzero = np.nonzero(_nonzero(expected))  # (k, j, i)
    if len(nonzero[0]):
        out["expected_bbox"] = [[int(nonzero[2].min()), int(nonzero[1].min()), int(nonzero[0].min())],
                                [int(nonzero[2].max()), int(nonzero[1].max()), int(nonzero[0].max())]]
    else:
        out["expected_bbox"] = None

    # every voxel of the array's box, and a margin of one voxel around it (must be background)
    dense = np.full((nx + 2, ny + 2, nz + 2, *tail), np.float32(-7.0), np.float32)
    grid.copyToArray(dense, ijk=(-1, -1, -1))
    got = np.swapaxes(dense, 0, 2)  # -> [z, y, x]
    inner = got[1:-1, 1:-1, 1:-1]
    differ = _nonzero(inner != expected)
    out["n_value_mismatch"] = int(differ.sum())
    out["max_abs_diff"] = float(np.abs(inner.astype(np.float64) - expected).max())
    if differ.any():
        k, j, i = (int(c[0]) for c in np.nonzero(differ))
        out["first_mismatch"] = {"ijk": [i, j, k], "got": np.asarray(inner[k, j, i]).tolist(),
                                 "expected": np.asarray(expected[k, j, i]).tolist()}
    shell = got.copy()
    shell[1:-1, 1:-1, 1:-1] = 0
    out["margin_nonzero"] = int(np.count_nonzero(shell))
    if original is not None:
        rel = np.abs(inner.astype(np.float64) - original) / np.maximum(np.abs(original.astype(np.float64)), 6.1e-5)
        out["max_rel_diff_from_original"] = float(rel.max())

    # the active voxels, one by one: exactly the non-zero voxels, each a leaf voxel (no tiles)
    active = set()
    tiles = 0
    for item in grid.citerOnValues():
        if item["count"] != 1:
            tiles += 1
            continue
        active.add(tuple(item["min"]))
    want = set(zip(nonzero[2].tolist(), nonzero[1].tolist(), nonzero[0].tolist()))
    out["active_tiles"] = tiles
    out["active_set_equal"] = active == want
    out["active_not_expected"] = len(active - want)
    out["expected_not_active"] = len(want - active)

    # accessor spot checks: value and state at the ijk points and just outside the box
    acc = grid.getConstAccessor()
    bad = []
    for p in list(ijk_points) + [(-1, 0, 0), (nx, ny, nz), (0, -1, 0), (0, 0, nz + 5)]:
        i, j, k = (int(c) for c in p)
        inside = 0 <= i < nx and 0 <= j < ny and 0 <= k < nz
        want_v = np.asarray(expected[k, j, i], np.float64) if inside else np.zeros(tail)
        v, on = acc.probeValue((i, j, k))
        v, value = np.asarray(v, np.float64), np.asarray(acc.getValue((i, j, k)), np.float64)
        if (v != want_v).any() or bool(on) != bool((want_v != 0.0).any()) or (value != want_v).any():
            bad.append([i, j, k, v.tolist(), bool(on), want_v.tolist()])
    out["accessor_bad"] = bad
    return out


def _nonzero(a):
    """Per voxel, whether a value (or any component of a vector) is not zero."""
    a = np.asarray(a)
    return (a != 0).any(axis=3) if a.ndim == 4 else a != 0


def main(argv):
    path, npz_path = argv[1], argv[2]
    data = np.load(npz_path)
    spec = json.loads(str(data["spec"]))
    result = {"library_version": list(vdb.LIBRARY_VERSION), "file_format_version": int(vdb.FILE_FORMAT_VERSION)}
    try:
        metas = vdb.readAllGridMetadata(path)
        result["metadata_only_names"] = [g.name for g in metas]
        grids, file_meta = vdb.readAll(path)
    except Exception as exc:  # report, don't crash: the test prints it
        result["error"] = f"{type(exc).__name__}: {exc}"
        print(json.dumps(result))
        return 0
    result["file_metadata"] = {k: _plain(v) for k, v in file_meta.items()}
    result["grid_names"] = [g.name for g in grids]
    result["grids"] = {}
    by_name = {g.name: g for g in grids}
    for name in spec["grids"]:
        if name not in by_name:
            continue
        expected = data["values/" + name]
        original = data["original/" + name] if ("original/" + name) in data.files else None
        result["grids"][name] = check_grid(by_name[name], expected, original, spec.get("ijk", []))
        # and reading that one grid alone, by name
        single = vdb.read(path, name)
        result["grids"][name]["read_by_name_active"] = int(single.activeVoxelCount())
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
