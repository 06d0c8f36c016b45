"""The OpenVDB writer, checked against the reference library.

The reference checks run ``tests/vdb_reference_check.py`` under Debian's ``/usr/bin/python3``, which owns
``pyopenvdb`` (apt packages python3-openvdb, libopenvdb-tools); they skip where that is missing, except under
CI (environment variable CI set), where a missing OpenVDB fails them. The round-trip, layout, argument and
atomicity tests need nothing but numpy.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cumuliform.export import vdb
from cumuliform.export.vdb import write_vdb
from cumuliform.grid import GridSpec
import vdb_reader
from vdb_reader import read_vdb

HERE = Path(__file__).resolve().parent
CHECK_SCRIPT = HERE / "vdb_reference_check.py"
DEBIAN_PYTHON = "/usr/bin/python3"


# --- the reference library ----------------------------------------------------------------------------------


def _pyopenvdb_available() -> bool:
    if not os.path.exists(DEBIAN_PYTHON):
        return False
    try:
        return subprocess.run([DEBIAN_PYTHON, "-c", "import pyopenvdb"], capture_output=True,
                              timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


_AVAILABLE = None


def _require(what: str, ok: bool) -> None:
    if ok:
        return
    message = f"{what} is not available (apt-get install python3-openvdb libopenvdb-tools)"
    if os.environ.get("CI"):
        pytest.fail(message + ": required under CI")
    pytest.skip(message)


@pytest.fixture(scope="module")
def openvdb():
    global _AVAILABLE
    if _AVAILABLE is None:
        _AVAILABLE = _pyopenvdb_available()
    _require(f"pyopenvdb for {DEBIAN_PYTHON}", _AVAILABLE)


def reference_check(tmp_path: Path, path: Path, expected: dict[str, np.ndarray], ijk, *,
                    originals: dict[str, np.ndarray] | None = None, env: dict | None = None) -> dict:
    """Run the reference check script on ``path``; its JSON result."""
    arrays = {f"values/{name}": np.ascontiguousarray(a, np.float32) for name, a in expected.items()}
    for name, a in (originals or {}).items():
        arrays[f"original/{name}"] = np.ascontiguousarray(a, np.float32)
    spec = {"grids": list(expected), "ijk": [list(map(int, p)) for p in ijk]}
    npz = tmp_path / f"{path.stem}.expected.npz"
    np.savez(npz, spec=np.array(json.dumps(spec)), **arrays)
    run_env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}  # not the venv's paths
    run_env.update(env or {})
    proc = subprocess.run([DEBIAN_PYTHON, str(CHECK_SCRIPT), str(path), str(npz)], capture_output=True,
                          text=True, timeout=600, env=run_env)
    assert proc.returncode == 0, f"reference check failed:\n{proc.stdout}\n{proc.stderr}"
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "error" not in result, f"OpenVDB could not read {path.name}: {result['error']}"
    return result


# --- test grids ---------------------------------------------------------------------------------------------


def blobs(shape, n_blobs, seed, floor=0.05) -> np.ndarray:
    """Random Gaussian blobs, cut to zero below ``floor``: sparse and cloud-like."""
    rng = np.random.default_rng(seed)
    nz, ny, nx = shape
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    out = np.zeros(shape, np.float64)
    for _ in range(n_blobs):
        cz, cy, cx = rng.uniform(0, nz), rng.uniform(0, ny), rng.uniform(0, nx)
        r = rng.uniform(2, max(3.0, min(shape) / 4))
        out += rng.uniform(0.3, 1.5) * np.exp(-((z - cz) ** 2 + (y - cy) ** 2 + (x - cx) ** 2) / (2 * r * r))
    out = out * (1 + 0.2 * rng.standard_normal(shape))
    out[out < floor] = 0
    return out.astype(np.float32)


def border_grid() -> np.ndarray:
    """Values on both sides of leaf (8), 16^3-node (128) boundaries on every axis, and at the corners."""
    a = np.zeros((131, 130, 137), np.float32)
    marks = [0, 7, 8, 15, 16, 63, 64, 127, 128, 129]
    v = 1.0
    for m in marks:
        for axis in range(3):
            idx = [5, 6, 9]
            idx[axis] = min(m, a.shape[axis] - 1)
            a[tuple(idx)] = v
            v += 0.25
    a[-1, -1, -1] = 9.5
    a[0, 0, 0] = 0.125
    a[127:129, 127:129, 127:129] = 3.0  # a 2^3 cube straddling the 128-boundary on all three axes
    return a


def far_grid() -> np.ndarray:
    """Long in x, past 4096 voxels: two 32^3 root children."""
    a = np.zeros((9, 3, 4100), np.float32)
    for x in (0, 1, 4095, 4096, 4097, 4099):
        a[8, 2, x] = 1.0 + x / 1000
    a[0, 0, 4096] = -2.5
    return a


def many_grids() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    single = np.zeros((5, 6, 7), np.float32)
    single[3, 2, 4] = 0.7
    temperature = rng.uniform(-40, 25, size=(20, 24, 40)).astype(np.float32)  # nearly all voxels active
    temperature[::3, ::5, ::7] = 0.0
    return {
        "density": blobs((37, 70, 129), 10, seed=1),
        "single": single,
        "borders": border_grid(),
        "far": far_grid(),
        "empty": np.zeros((16, 9, 20), np.float32),
        "temperature": temperature,
    }


TRANSFORM = GridSpec(origin=(-1234.5, 250.0, 75.0), voxel_size=25.0, shape=(200, 200, 5000))
"""Big enough for every test array: arrays start at its voxel [0, 0, 0]."""
IJK = [(0, 0, 0), (1, 2, 3), (128, 69, 36), (4099, 2, 8), (-3, 7, 11)]


def gridspec_centre(transform, ijk) -> np.ndarray:
    """What cumuliform's GridSpec says: origin + (index + 0.5) * voxel_size."""
    return np.asarray(transform.origin, np.float64) + (np.asarray(ijk, np.float64) + 0.5) * np.asarray(
        transform.voxel_size, np.float64)


def assert_matches(result: dict, expected: dict[str, np.ndarray], transform, half: set[str] = frozenset()):
    assert result["file_format_version"] >= 224
    assert sorted(result["grid_names"]) == sorted(expected)  # (readAll lists them by name)
    assert sorted(result["metadata_only_names"]) == sorted(expected)
    assert result["file_metadata"]["creator"] == "cumuliform"
    voxel = np.broadcast_to(np.asarray(transform.voxel_size, np.float64), (3,))
    for name, want in expected.items():
        g = result["grids"][name]
        where = f"grid {name!r}"
        assert g["name"] == name
        assert g["value_type"] == "float", where
        assert g["class"] == "fog volume", where
        assert g["metadata"]["class"] == "fog volume", where
        assert g["half"] is (name in half), where
        assert g["metadata"]["is_saved_as_half_float"] is (name in half), where
        assert g["background"] == 0.0, where
        assert g["tree_depth"] == 4 and g["node_log2_dims"] == [0, 5, 4, 3], where
        assert g["n_value_mismatch"] == 0, (where, g.get("first_mismatch"))
        assert g["margin_nonzero"] == 0, where
        n = int(np.count_nonzero(want))
        assert g["active_voxel_count"] == n == g["expected_active"] == g["read_by_name_active"], where
        assert g["metadata"]["file_voxel_count"] == n, where
        assert g["active_set_equal"] and g["active_tiles"] == 0, (where, g["active_not_expected"],
                                                                  g["expected_not_active"])
        assert g["accessor_bad"] == [], where
        if n:
            assert g["bbox"] == g["expected_bbox"], where
            assert [list(g["metadata"]["file_bbox_min"]), list(g["metadata"]["file_bbox_max"])] == g["bbox"], where
        else:
            assert g["leaf_count"] == 0, where
        assert np.allclose(g["voxel_size"], voxel, rtol=0, atol=0), where
        world = np.array(g["index_to_world"])
        assert np.allclose(world, gridspec_centre(transform, IJK), rtol=1e-12, atol=1e-9), where
        assert g["metadata"]["cumuliform_shape"] == list(want.shape[::-1]), where


# --- against the reference library --------------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["none", "zip"])
def test_reference_reads_every_grid_exactly(openvdb, tmp_path, compression):
    grids = many_grids()
    path = tmp_path / f"many_{compression}.vdb"
    infos = write_vdb(path, grids, grid=TRANSFORM, compression=compression)
    assert [i.name for i in infos] == list(grids)
    result = reference_check(tmp_path, path, grids, IJK)
    assert_matches(result, grids, TRANSFORM)
    # dyadic origin and voxel size: the index-to-world map is exact, not merely close
    for name in grids:
        assert np.array_equal(np.array(result["grids"][name]["index_to_world"]), gridspec_centre(TRANSFORM, IJK))
    # leaves (x, z) at (0, 8), (4088, 8), (4096, 8), (4096, 0), under two root children
    assert result["grids"]["far"]["leaf_count"] == 4
    assert result["grids"]["density"]["metadata"]["file_compression"] == (
        "zip + active values" if compression == "zip" else "active values")


def test_reference_without_delayed_loading(openvdb, tmp_path):
    """OpenVDB reads leaf buffers lazily from a memory map by default; read them eagerly too."""
    grids = {"density": blobs((24, 33, 50), 5, seed=3), "borders": border_grid()}
    path = tmp_path / "eager.vdb"
    write_vdb(path, grids, grid=TRANSFORM)
    result = reference_check(tmp_path, path, grids, IJK, env={"OPENVDB_DISABLE_DELAYED_LOAD": "1"})
    assert_matches(result, grids, TRANSFORM)


@pytest.mark.parametrize("compression", ["none", "zip"])
def test_reference_half_float(openvdb, tmp_path, compression):
    density = blobs((30, 41, 52), 6, seed=5)
    density[0, 0, 0] = 1e-9     # underflows float16: must become background, not an active zero
    density[1, 0, 0] = 65504.0  # float16's largest
    density[2, 0, 0] = -3.0e-5  # a subnormal half
    full = blobs((30, 41, 52), 4, seed=6)
    path = tmp_path / "half.vdb"
    infos = write_vdb(path, {"density": density, "full": full}, grid=TRANSFORM, half=["density"],
                      compression=compression)
    assert [i.half for i in infos] == [True, False]
    stored = density.astype(np.float16).astype(np.float32)
    assert stored[0, 0, 0] == 0 and infos[0].active_voxels == np.count_nonzero(stored)
    result = reference_check(tmp_path, path, {"density": stored, "full": full}, IJK,
                             originals={"density": density})
    assert_matches(result, {"density": stored, "full": full}, TRANSFORM, half={"density"})
    # within float16 rounding of the float32 values (half an ulp: 2^-11 relative, normal range)
    assert result["grids"]["density"]["max_rel_diff_from_original"] <= 2.0 ** -11 + 1e-12


def test_reference_transform_of_a_gridspec(openvdb, tmp_path):
    a = blobs((12, 17, 9), 3, seed=9)
    spec = GridSpec(origin=(1234.567, -89.1, 3.3), voxel_size=33.3, shape=a.shape)
    path = tmp_path / "spec.vdb"
    write_vdb(path, {"density": a}, grid=spec)
    result = reference_check(tmp_path, path, {"density": a}, IJK)
    assert_matches(result, {"density": a}, spec)
    g = result["grids"]["density"]
    assert g["transform_type"] == "UniformScaleTranslateMap"
    # the voxel centres GridSpec itself computes, for the points inside its box
    for n, (i, j, k) in enumerate(IJK[:2]):
        centre = [spec.voxel_centres("x")[i], spec.voxel_centres("y")[j], spec.voxel_centres("z")[k]]
        assert np.allclose(g["index_to_world"][n], centre, rtol=0, atol=1e-9)


def test_vdb_print_lists_grids_and_voxel_counts(tmp_path):
    _require("vdb_print", shutil.which("vdb_print") is not None)
    grids = many_grids()
    path = tmp_path / "print.vdb"
    write_vdb(path, grids, grid=TRANSFORM)
    proc = subprocess.run(["vdb_print", "-l", "-m", str(path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    counts, name = {}, None
    for line in out.splitlines():
        if line.startswith("Name:"):
            name = line.split(":", 1)[1].strip()
        elif line.strip().startswith("Number of active voxels:"):
            counts[name] = int(line.split(":", 1)[1].replace(",", ""))
    assert counts == {name: int(np.count_nonzero(a)) for name, a in grids.items()}  # (listed by name)
    assert "creator: cumuliform" in out
    assert "class: fog volume" in out
    assert "Tree_float_5_4_3" in out
    assert "voxel size: 25" in out
    # and the short listing (no -l): one line per grid
    short = subprocess.run(["vdb_print", str(path)], capture_output=True, text=True, timeout=300)
    assert short.returncode == 0 and all(n in short.stdout for n in grids)


# --- without the reference: round trip, layout, arguments ----------------------------------------------------


@pytest.mark.parametrize("compression", ["none", "zip"])
@pytest.mark.parametrize("half", [False, True])
def test_round_trip(tmp_path, compression, half):
    grids = many_grids()
    if half:
        grids = {k: np.clip(v, -60000, 60000) for k, v in grids.items()}
    path = tmp_path / "rt.vdb"
    infos = write_vdb(path, grids, grid=TRANSFORM, compression=compression, half=half,
                      metadata={"frame": 12, "time_s": 1.5, "scene": "fig1"})
    back, file_meta = read_vdb(path)
    assert file_meta == {"creator": "cumuliform", "frame": 12, "time_s": 1.5, "scene": "fig1"}
    assert list(back) == list(grids)
    for info, (name, a) in zip(infos, grids.items()):
        want = a.astype(np.float16).astype(np.float32) if half else a
        g = back[name]
        assert g.half is half and g.metadata["is_saved_as_half_float"] is half
        assert np.array_equal(g.dense(), want), name
        assert g.active_voxels == info.active_voxels == np.count_nonzero(want)
        assert g.tiles == []
        assert g.scale == (25.0, 25.0, 25.0)
        assert np.array_equal(g.index_to_world(IJK), gridspec_centre(TRANSFORM, IJK))
        assert g.metadata["class"] == "fog volume" and g.metadata["name"] == name


def test_threshold_drops_small_values_and_leaves():
    a = np.zeros((16, 16, 16), np.float32)
    a[0, 0, 0] = 0.001   # leaf 0: only a small value -> no leaf at all
    a[9, 9, 9] = 0.5     # leaf (1, 1, 1)
    a[9, 9, 10] = 0.002  # same leaf, dropped
    a[12, 12, 12] = -0.7  # negative values count by magnitude
    infos = write_vdb_to_memory({"d": a}, threshold=0.01)
    assert infos[0].active_voxels == 2 and infos[0].leaf_count == 1
    assert infos[0].bbox_min == (9, 9, 9) and infos[0].bbox_max == (12, 12, 12)
    infos = write_vdb_to_memory({"d": a})  # default: every non-zero voxel
    assert infos[0].active_voxels == 4 and infos[0].leaf_count == 2


def write_vdb_to_memory(grids, **kw):
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "x.vdb"
        infos = write_vdb(path, grids, grid=TRANSFORM, **kw)
        back, _ = read_vdb(path)
        for info in infos:
            assert back[info.name].active_voxels == info.active_voxels
        return infos


def test_threshold_round_trip_values(tmp_path):
    a = blobs((20, 20, 20), 4, seed=11, floor=0.0)
    path = tmp_path / "t.vdb"
    write_vdb(path, {"density": a, "raw": a}, grid=TRANSFORM, threshold={"density": 0.1})
    back, _ = read_vdb(path)
    assert np.array_equal(back["density"].dense(), np.where(np.abs(a) > 0.1, a, 0))
    assert np.array_equal(back["raw"].dense(), a)


def test_file_layout_header(tmp_path):
    path = tmp_path / "h.vdb"
    write_vdb(path, {"density": many_grids()["single"]}, grid=TRANSFORM)
    b = path.read_bytes()
    magic, version, major, minor, offsets = struct.unpack_from("<qIIIB", b, 0)
    assert (magic, version, offsets) == (0x56444220, 224, 1)
    assert b[:4] == b" BDV"
    uid = b[21:57].decode("ascii")
    assert len(uid) == 36 and uid.count("-") == 4
    # a fresh UUID per file
    write_vdb(tmp_path / "h2.vdb", {"density": many_grids()["single"]}, grid=TRANSFORM)
    assert (tmp_path / "h2.vdb").read_bytes()[21:57] != b[21:57]


def test_grid_offsets_point_at_each_grid(tmp_path):
    """The descriptor's end position of each grid is where the next grid's descriptor starts."""
    grids = many_grids()
    path = tmp_path / "o.vdb"
    write_vdb(path, grids, grid=TRANSFORM)
    b = path.read_bytes()
    r = vdb_reader._Reader(b)
    r.unpack("qIIIB"), r.take(36), r.metamap()
    (n,) = r.unpack("I")
    assert n == len(grids)
    for name in grids:
        assert r.string() == name
        assert r.string() == "Tree_float_5_4_3"
        assert r.string() == ""
        grid_pos, block_pos, end_pos = r.unpack("3q")
        assert grid_pos == r.buf.tell()
        assert grid_pos < block_pos <= end_pos <= len(b)
        r.buf.seek(end_pos)
    assert r.buf.tell() == len(b)


def test_leaf_order_is_openvdb_tree_order(tmp_path):
    """Leaves beyond x = 128 must come after the y/z neighbours of their 16^3 node, as OpenVDB iterates."""
    a = np.zeros((8, 136, 136), np.float32)
    a[0, 0, 130] = 1.0   # 16^3 node x=1
    a[0, 130, 0] = 2.0   # 16^3 node y=1
    a[0, 0, 0] = 3.0
    tree = vdb._build_tree(a, a != 0)
    # (x, y, z) leaf coordinates in serialization order: node (0,0,0) first, then (0,1,0), then (1,0,0)
    assert tree.coords.tolist() == [[0, 0, 0], [0, 16, 0], [16, 0, 0]]


def test_rejects_bad_arguments(tmp_path):
    a = np.ones((2, 2, 2), np.float32)
    path = tmp_path / "bad.vdb"
    with pytest.raises(ValueError, match="grids"):
        write_vdb(path, {}, grid=TRANSFORM)
    with pytest.raises(ValueError, match="3-D"):
        write_vdb(path, {"d": np.ones((2, 2))}, grid=TRANSFORM)
    with pytest.raises(ValueError, match="NaN"):
        write_vdb(path, {"d": np.full((2, 2, 2), np.nan)}, grid=TRANSFORM)
    with pytest.raises(ValueError, match="name"):
        write_vdb(path, {"": a}, grid=TRANSFORM)
    with pytest.raises(ValueError, match="GridSpec"):
        write_vdb(path, {"d": a}, grid=(0, 0, 0))
    with pytest.raises(ValueError, match="larger than the GridSpec"):
        write_vdb(path, {"d": a}, grid=GridSpec((0, 0, 0), 1.0, (2, 1, 2)))
    with pytest.raises(ValueError, match="compression"):
        write_vdb(path, {"d": a}, grid=TRANSFORM, compression="blosc")
    with pytest.raises(ValueError, match="half"):
        write_vdb(path, {"d": a}, grid=TRANSFORM, half=["nope"])
    with pytest.raises(ValueError, match="float16"):
        write_vdb(path, {"d": a * 1e6}, grid=TRANSFORM, half=True)
    with pytest.raises(ValueError, match="threshold"):
        write_vdb(path, {"d": a}, grid=TRANSFORM, threshold=-1)
    with pytest.raises(ValueError, match="grid_class"):
        write_vdb(path, {"d": a}, grid=TRANSFORM, grid_class="cloud")
    with pytest.raises(ValueError, match="metadata"):
        write_vdb(path, {"d": a}, grid=TRANSFORM, metadata={"x": object()})
    assert not path.exists()
    assert list(tmp_path.iterdir()) == []


def test_failure_mid_write_leaves_no_file(tmp_path, monkeypatch):
    grids = many_grids()
    path = tmp_path / "sub" / "frame_0001.vdb"
    calls = []
    real = vdb._write_grid

    def failing(f, name, *args, **kw):
        calls.append(name)
        if len(calls) == 3:  # two grids are already in the temp file
            f.write(b"partial")
            raise OSError("disk full")
        return real(f, name, *args, **kw)

    monkeypatch.setattr(vdb, "_write_grid", failing)
    with pytest.raises(OSError, match="disk full"):
        write_vdb(path, grids, grid=TRANSFORM)
    assert not path.exists()
    assert list(path.parent.iterdir()) == []  # no temp file either

    # an existing file is left as it was
    monkeypatch.setattr(vdb, "_write_grid", real)
    write_vdb(path, {"density": grids["single"]}, grid=TRANSFORM)
    before = path.read_bytes()
    calls.clear()
    monkeypatch.setattr(vdb, "_write_grid", failing)
    with pytest.raises(OSError):
        write_vdb(path, grids, grid=TRANSFORM)
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["frame_0001.vdb"]


def test_sparse_cloud_is_small_and_quick(tmp_path):
    """A cloud-like 128 x 128 x 64 grid: only the leaves with cloud are stored."""
    import time

    a = blobs((64, 128, 128), 12, seed=2, floor=0.2)
    path = tmp_path / "cloud.vdb"
    t0 = time.perf_counter()
    infos = write_vdb(path, {"density": a}, grid=TRANSFORM)
    elapsed = time.perf_counter() - t0
    n = np.count_nonzero(a)
    assert infos[0].active_voxels == n
    size = path.stat().st_size
    # active values + masks of the touched leaves + small headers; never the dense 4 MB
    assert size < n * 4 + infos[0].leaf_count * (64 * 2 + 1) + 200_000
    assert size < a.nbytes
    assert elapsed < 10, elapsed


def test_other_dtypes_are_stored_as_float32(tmp_path):
    a = np.zeros((3, 4, 5), np.float64)
    a[1, 2, 3] = 0.1  # not a float32 number: rounded
    b = np.zeros((3, 4, 5), np.int16)
    b[0, 0, 0] = 7
    path = tmp_path / "d.vdb"
    write_vdb(path, {"a": a, "b": b}, grid=TRANSFORM)
    back, _ = read_vdb(path)
    assert back["a"].dense().dtype == np.float32
    assert np.array_equal(back["a"].dense(), a.astype(np.float32))
    assert np.array_equal(back["b"].dense(), b.astype(np.float32))


def test_read_vdb_reads_openvdb_headers_and_refuses_blosc(openvdb, tmp_path):
    """A file written by OpenVDB itself (Blosc-compressed by default): read_vdb says so instead of misreading."""
    path = tmp_path / "native.vdb"
    code = ("import pyopenvdb as vdb, numpy as np, sys\n"
            "a = np.zeros((9, 9, 9), np.float32); a[1, 2, 3] = 1\n"
            "g = vdb.FloatGrid(); g.copyFromArray(a); g.name = 'density'\n"
            "vdb.write(sys.argv[1], [g], metadata={'creator': 'openvdb'})\n")
    proc = subprocess.run([DEBIAN_PYTHON, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    with pytest.raises(ValueError, match="Blosc"):
        read_vdb(path)


# --- vector grids (vec3s: velocity), file metadata, file names -----------------------------------------------


def swirl(shape=(30, 41, 140), seed=4) -> np.ndarray:
    """A sparse [z, y, x, 3] vector field: a rotating blob, components of both signs, one voxel with only vz."""
    rng = np.random.default_rng(seed)
    density = blobs(shape, 6, seed=seed)
    z, y, x = np.meshgrid(*(np.arange(n, dtype=np.float32) for n in shape), indexing="ij")
    v = np.stack([-(y - shape[1] / 2), x - shape[2] / 2, rng.normal(size=shape).astype(np.float32)], axis=-1)
    v = np.where((density > 0)[..., None], v, 0).astype(np.float32)
    v[0, 0, 0] = (0.0, 0.0, 2.5)
    return v


@pytest.mark.parametrize("compression", ["none", "zip"])
@pytest.mark.parametrize("half", [False, True])
def test_reference_reads_vector_grids_exactly(openvdb, tmp_path, compression, half):
    vel = swirl()
    density = blobs((30, 41, 140), 6, seed=4)
    path = tmp_path / f"vel_{half}_{compression}.vdb"
    infos = write_vdb(path, {"density": density, "vel": vel}, grid=TRANSFORM, half=half, compression=compression,
                      grid_class={"vel": "unknown"}, grid_metadata={"vel": {"vector_type": "contravariant relative"}})
    stored = vel.astype(np.float16).astype(np.float32) if half else vel
    assert infos[1].active_voxels == np.count_nonzero((stored != 0).any(axis=3))
    result = reference_check(tmp_path, path, {"density": density.astype(np.float16).astype(np.float32) if half
                                              else density, "vel": stored}, IJK)
    g = result["grids"]["vel"]
    assert g["value_type"] == "vec3s" and g["class"] == "unknown" and g["half"] is half
    assert g["vector_type"] == "contravariant relative"  # OpenVDB's own reading of the metadata
    assert g["n_value_mismatch"] == 0, g.get("first_mismatch")
    assert g["margin_nonzero"] == 0 and g["accessor_bad"] == []
    assert g["active_voxel_count"] == g["expected_active"] == g["read_by_name_active"]
    assert g["active_set_equal"] and g["active_tiles"] == 0
    assert g["bbox"] == g["expected_bbox"]
    assert np.allclose(np.array(g["index_to_world"]), gridspec_centre(TRANSFORM, IJK), rtol=0, atol=1e-9)
    assert result["grids"]["density"]["n_value_mismatch"] == 0


def test_vdb_print_names_the_vector_tree(tmp_path):
    _require("vdb_print", shutil.which("vdb_print") is not None)
    path = tmp_path / "v.vdb"
    write_vdb(path, {"vel": swirl()}, grid=TRANSFORM, grid_class="unknown")
    out = subprocess.run(["vdb_print", "-l", str(path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "Tree_vec3s_5_4_3" in out.stdout and "Background value: [0, 0, 0]" in out.stdout


@pytest.mark.parametrize("compression", ["none", "zip"])
@pytest.mark.parametrize("half", [False, True])
def test_vector_round_trip(tmp_path, compression, half):
    vel = swirl(seed=8)
    path = tmp_path / "v.vdb"
    write_vdb(path, {"vel": vel, "density": blobs((30, 41, 140), 3, seed=8)}, grid=TRANSFORM, half=half,
              compression=compression)
    back, _ = read_vdb(path)
    want = vel.astype(np.float16).astype(np.float32) if half else vel
    assert back["vel"].grid_type == "Tree_vec3s_5_4_3" and back["vel"].half is half
    assert np.array_equal(back["vel"].dense(), want)


def test_vector_threshold_is_on_the_length():
    v = np.zeros((8, 8, 8, 3), np.float32)
    v[1, 1, 1] = (0.03, 0.04, 0.0)   # length 0.05: dropped at 0.06
    v[2, 2, 2] = (0.0, 0.0, -0.07)   # kept
    infos = write_vdb_to_memory({"vel": v}, threshold=0.06)
    assert infos[0].active_voxels == 1 and infos[0].bbox_min == (2, 2, 2)


def test_vector_grids_refuse_other_shapes(tmp_path):
    with pytest.raises(ValueError, match=r"\[z, y, x, 3\]"):
        write_vdb(tmp_path / "x.vdb", {"vel": np.zeros((2, 2, 2, 2), np.float32)}, grid=TRANSFORM)
    with pytest.raises(ValueError, match="float16"):
        write_vdb(tmp_path / "x.vdb", {"vel": np.full((2, 2, 2, 3), 1e5, np.float32)}, grid=TRANSFORM, half=True)
    assert not list(tmp_path.iterdir())


def test_file_metadata_reads_back_without_the_grids(tmp_path):
    meta = {"scene": "fig5", "step": 420, "time_s": 4200.0, "camera_position": (1.5, -2.0, 3.25),
            "camera_width": 96, "ground": True, "grid_shape_xyz": (37, 32, 83)}
    path = tmp_path / "m.vdb"
    write_vdb(path, {"density": blobs((9, 9, 9), 2, seed=1)}, grid=TRANSFORM, metadata=meta)
    assert vdb.read_vdb_metadata(path) == {"creator": "cumuliform", **meta}
    (tmp_path / "not.vdb").write_bytes(b"hello, world, this is not a VDB file")
    with pytest.raises(ValueError, match="not an OpenVDB file"):
        vdb.read_vdb_metadata(tmp_path / "not.vdb")
    path.write_bytes(path.read_bytes()[:70])
    with pytest.raises(ValueError, match="ends inside its metadata"):
        vdb.read_vdb_metadata(path)


@pytest.mark.parametrize("pattern", ["vdb/cloud.{step:04d}.vdb", "density_{step:05d}.vdb", "fig5/v2_{step}.vdb",
                                     "c.{step:06d}.vdb"])
def test_file_name_patterns_dccs_read_as_sequences(pattern):
    assert vdb.check_pattern(pattern) == pattern
    assert vdb.VdbOutput(pattern=pattern).files(42) == [f"exports/{pattern.format(step=42)}"]


@pytest.mark.parametrize("pattern, problem", [
    ("cloud.vdb", "one field"), ("cloud.{step}.{step}.vdb", "one field"), ("cloud.{frame}.vdb", "one field"),
    ("cloud.{step:04d}.v2.vdb", "digits"), ("cloud2{step:04d}.vdb", "digits"), ("cloud.{step:04d}.exr", ".vdb"),
    ("/tmp/cloud.{step}.vdb", "inside exports"), ("../cloud.{step}.vdb", "inside exports"),
    ("cloud.{step:s}.vdb", "cloud.{step:s}.vdb"), ("cloud.{step.real}.vdb", "one field"), ("cloud.{.vdb", "{"),
])
def test_bad_file_name_patterns_are_one_line(pattern, problem):
    from cumuliform.export.base import OutputError

    with pytest.raises(OutputError, match="--vdb-pattern") as error:
        vdb.check_pattern(pattern)
    assert problem in str(error.value) and "\n" not in str(error.value)


def test_velocity_padding_is_the_weighted_mean_of_the_cloud_around_each_clear_voxel():
    """Brute force: each clear voxel within ``reach`` (a cube) of cloud takes the density-weighted mean of the
    velocities there; cloud voxels keep theirs; the rest is 0."""
    rng = np.random.default_rng(1)
    density = np.zeros((20, 22, 24), np.float32)
    density[5:9, 6:10, 10:13] = rng.random((4, 4, 3)) + 0.1
    density[0, 0, 23] = 0.5  # at the grid's edge
    velocity = np.zeros((*density.shape, 3), np.float32)
    velocity[density > 0] = rng.normal(size=(int((density > 0).sum()), 3))
    density[14:17, 2:5, 2:5] = 0.3  # a cloud that stands still: its zeros count in the means around it
    density[5, 6, 10] = 0.2
    velocity[5, 6, 10] = 0.0
    reach = 3
    expected = np.zeros_like(velocity)
    for k, j, i in np.ndindex(density.shape):
        if density[k, j, i] > 0:
            expected[k, j, i] = velocity[k, j, i]
            continue
        box = tuple(slice(max(c - reach, 0), c + reach + 1) for c in (k, j, i))
        w = density[box].astype(np.float64)
        if w.sum() > 0:
            expected[k, j, i] = (w[..., None] * velocity[box]).sum(axis=(0, 1, 2)) / w.sum()
    np.testing.assert_allclose(vdb.pad_velocity(velocity, density, reach), expected, rtol=1e-5, atol=1e-6)
    assert not vdb.pad_velocity(velocity, np.zeros_like(density), reach).any()
