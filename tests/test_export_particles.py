"""Particle cache exports: PLY, npz and time-sampled USD points; round trips, headers, atomicity, argument errors."""

import importlib.util

import os

import numpy as np
import plyfile
import pytest

from cumuliform.export import particles
from cumuliform.export.particles import (
    check_attributes,
    read_npz,
    read_ply,
    read_usd_points,
    step_attributes,
    stitch_usd_frames,
    write_npz,
    write_ply,
    write_usd_points,
)


def synthetic(n=7, seed=0, water=True):
    rng = np.random.default_rng(seed)
    attributes = {
        "position": (rng.normal(size=(n, 3)) * 1000).astype(np.float32),
        "level": rng.integers(1, 6, n).astype(np.uint8),
        "copy_id": rng.integers(0, 2**31 - 1, n).astype(np.int32),
        "age": (rng.random(n) * 100).astype(np.float32),
    }
    if water:
        attributes["cloud_water"] = (rng.random(n) * 1e-3).astype(np.float32)
    return attributes


def assert_same(got, expected):
    assert set(got) == set(expected)
    for name, value in expected.items():
        assert got[name].dtype == value.dtype, name
        assert got[name].shape == value.shape, name
        np.testing.assert_array_equal(got[name], value, err_msg=name)


def listing(directory):
    return sorted(p.name for p in directory.iterdir())


# ------------------------------------------------------------------------------------------------------ PLY


@pytest.mark.parametrize("water", [True, False])
def test_ply_round_trip_is_exact(tmp_path, water):
    attributes = synthetic(water=water)
    attributes["position"][0] = [np.float32(1e-30), np.float32(-3.4e38), np.float32(np.pi)]  # bits, not text
    path = write_ply(tmp_path / "frame.ply", attributes)
    assert path == tmp_path / "frame.ply"
    assert_same(read_ply(path), attributes)
    assert listing(tmp_path) == ["frame.ply"]


def test_ply_header_is_binary_little_endian_with_the_properties(tmp_path):
    path = write_ply(tmp_path / "frame.ply", synthetic(5), comments=["step 420"])
    raw = path.read_bytes()
    header = raw[: raw.index(b"end_header\n") + len(b"end_header\n")].decode("ascii").splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    assert "element vertex 5" in header
    properties = [line for line in header if line.startswith("property")]
    assert properties == ["property float x", "property float y", "property float z", "property uchar level",
                          "property int copy_id", "property float age", "property float cloud_water"]
    assert "comment step 420" in header
    assert len(raw) - len("\n".join(header)) - 1 == 5 * 25  # 25 bytes per particle, nothing else
    # plyfile agrees
    assert plyfile.PlyData.read(str(path)).byte_order == "<"


def test_ply_without_water_and_empty_frame(tmp_path):
    attributes = synthetic(0, water=False)
    path = write_ply(tmp_path / "empty.ply", attributes)
    assert b"cloud_water" not in path.read_bytes()
    assert_same(read_ply(path), attributes)


def test_ply_read_rejects_foreign_types(tmp_path):
    vertex = np.zeros(3, dtype=[("x", "<f8"), ("y", "<f4"), ("z", "<f4"), ("level", "u1"), ("copy_id", "<i4"),
                                ("age", "<f4")])
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")]).write(str(tmp_path / "f.ply"))
    with pytest.raises(ValueError, match="'x'"):
        read_ply(tmp_path / "f.ply")


# ------------------------------------------------------------------------------------------------------ npz


@pytest.mark.parametrize("compressed", [False, True])
def test_npz_round_trip(tmp_path, compressed):
    attributes = synthetic(50)
    path = write_npz(tmp_path / "frame.npz", attributes, compressed=compressed)
    assert_same(read_npz(path), attributes)
    assert listing(tmp_path) == ["frame.npz"]


def test_npz_keeps_the_path_as_given(tmp_path):
    write_npz(tmp_path / "frame.cache", synthetic(water=False))
    assert listing(tmp_path) == ["frame.cache"]
    assert set(read_npz(tmp_path / "frame.cache")) == {"position", "level", "copy_id", "age"}


def test_compression_shrinks_redundant_data(tmp_path):
    attributes = synthetic(10_000)
    attributes["level"][:] = 1
    attributes["copy_id"][:] = 3
    plain = write_npz(tmp_path / "a.npz", attributes).stat().st_size
    small = write_npz(tmp_path / "b.npz", attributes, compressed=True).stat().st_size
    assert plain >= 10_000 * 25 and small < plain


# ------------------------------------------------------------------------------------------------------ USD

needs_usd = pytest.mark.skipif(importlib.util.find_spec("pxr") is None, reason="usd-core is not installed")


def animation(counts=(0, 3, 8, 5), water=True):
    return [(float(10 * i), synthetic(n, seed=i, water=water)) for i, n in enumerate(counts)]


@needs_usd
@pytest.mark.parametrize("suffix", [".usdc", ".usda", ".usd"])
def test_usd_round_trip(tmp_path, suffix):
    frames = animation()
    path = write_usd_points(tmp_path / f"clouds{suffix}", frames, fps=12.0, width_m=30.0)
    assert listing(tmp_path) == [f"clouds{suffix}"]
    back = read_usd_points(path)
    assert [t for t, _ in back] == [t for t, _ in frames]
    for (_, got), (_, expected) in zip(back, frames):
        assert_same(got, expected)


@needs_usd
def test_usd_stage_as_tools_see_it(tmp_path):
    from pxr import Usd, UsdGeom

    frames = animation(water=False)
    path = write_usd_points(tmp_path / "clouds.usdc", frames, fps=12.0, width_m=30.0)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 12.0 and stage.GetFramesPerSecond() == 12.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 30.0)
    assert stage.GetDefaultPrim().GetPath() == "/Cloud"
    points = UsdGeom.Points(stage.GetPrimAtPath("/Cloud/Particles"))
    assert list(points.GetPointsAttr().GetTimeSamples()) == [0.0, 10.0, 20.0, 30.0]
    for time, attributes in frames:
        n = len(attributes["position"])
        assert points.GetPointCount(time) == n
        np.testing.assert_array_equal(np.asarray(points.GetPointsAttr().Get(time)).reshape(-1, 3),
                                      attributes["position"])
        api = UsdGeom.PrimvarsAPI(points)
        for name in ("level", "copy_id", "age"):
            primvar = api.GetPrimvar(name)
            assert primvar.GetInterpolation() == UsdGeom.Tokens.vertex
            assert primvar.GetAttr().GetTimeSamples() == [0.0, 10.0, 20.0, 30.0]
            np.testing.assert_array_equal(np.asarray(primvar.Get(time)), attributes[name])
        assert not api.HasPrimvar("cloud_water")
        if n:
            extent = np.asarray(points.GetExtentAttr().Get(time))
            assert np.all(extent[0] <= attributes["position"].min(0))
            assert np.all(extent[1] >= attributes["position"].max(0))
    assert list(points.GetWidthsAttr().Get()) == [30.0]
    assert points.GetWidthsInterpolation() == UsdGeom.Tokens.constant


@needs_usd
def test_usd_rejects_bad_frames_and_arguments(tmp_path):
    target = tmp_path / "clouds.usdc"
    with pytest.raises(ValueError, match="at least one frame"):
        write_usd_points(target, [])
    with pytest.raises(ValueError, match="time codes must increase"):
        write_usd_points(target, [(1.0, synthetic()), (1.0, synthetic())])
    with pytest.raises(ValueError, match="time code"):
        write_usd_points(target, [(float("nan"), synthetic())])
    with pytest.raises(ValueError, match="differ from the first frame"):
        write_usd_points(target, [(0, synthetic()), (1, synthetic(water=False))])
    with pytest.raises(ValueError, match="frame 1"):
        write_usd_points(target, [(0, synthetic()), synthetic()])
    with pytest.raises(ValueError, match="'age'"):
        bad = synthetic()
        bad["age"] = bad["age"].astype(np.float64)
        write_usd_points(target, [(0, synthetic()), (1, bad)])
    with pytest.raises(ValueError, match="must end in"):
        write_usd_points(tmp_path / "clouds.usdz", animation())
    with pytest.raises(ValueError, match="prim_path"):
        write_usd_points(target, animation(), prim_path="Cloud")
    with pytest.raises(ValueError, match="fps"):
        write_usd_points(target, animation(), fps=0)
    assert listing(tmp_path) == []


@needs_usd
def test_usd_export_failure_leaves_earlier_file_and_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "clouds.usdc"
    write_usd_points(target, animation())
    good = target.read_bytes()

    def torn(layer, temp):
        temp.write_bytes(b"PXR-USDC partial")
        raise OSError("disk full")

    monkeypatch.setattr(particles, "_export", torn)
    with pytest.raises(OSError, match="disk full"):
        write_usd_points(target, animation((4, 4)))
    assert listing(tmp_path) == ["clouds.usdc"]
    assert target.read_bytes() == good


@needs_usd
def test_usd_failing_frame_source_writes_nothing(tmp_path):
    def frames():
        yield 0.0, synthetic()
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError):
        write_usd_points(tmp_path / "clouds.usdc", frames())
    assert listing(tmp_path) == []


# ------------------------------------------------------------------------------------------------------ atomicity


def _torn_ply(self, stream):
    stream.write(b"ply\nformat binary_little_endian 1.0\n")
    raise OSError("disk full")


def _torn_npz(stream, array, **options):
    stream.write(b"\x93NUMPY partial")
    raise OSError("disk full")


@pytest.mark.parametrize("kind", ["ply", "npz", "npz_compressed"])
def test_failure_mid_write_leaves_no_file_and_no_temp(tmp_path, monkeypatch, kind):
    write = {"ply": write_ply, "npz": write_npz, "npz_compressed": lambda p, a: write_npz(p, a, compressed=True)}[kind]
    if kind == "ply":
        monkeypatch.setattr(plyfile.PlyData, "write", _torn_ply)
    else:
        monkeypatch.setattr(np.lib.format, "write_array", _torn_npz)
    with pytest.raises(OSError, match="disk full"):
        write(tmp_path / "frame.out", synthetic())
    assert listing(tmp_path) == []


@pytest.mark.parametrize("kind", ["ply", "npz"])
def test_failure_mid_write_keeps_the_earlier_good_file(tmp_path, monkeypatch, kind):
    write, read = (write_ply, read_ply) if kind == "ply" else (write_npz, read_npz)
    path = tmp_path / f"frame.{kind}"
    earlier = synthetic(9, seed=1)
    write(path, earlier)
    if kind == "ply":
        monkeypatch.setattr(plyfile.PlyData, "write", _torn_ply)
    else:
        monkeypatch.setattr(np.lib.format, "write_array", _torn_npz)
    with pytest.raises(OSError):
        write(path, synthetic(4, seed=2))
    monkeypatch.undo()
    assert listing(tmp_path) == [path.name]
    assert_same(read(path), earlier)


@pytest.mark.parametrize("compressed", [False, True])
def test_npz_has_the_same_bytes_every_time_and_numpy_reads_it(tmp_path, compressed):
    first, second = tmp_path / "a.npz", tmp_path / "b.npz"
    write_npz(first, synthetic(), compressed=compressed)
    os.utime(tmp_path, (0, 0))  # another moment: np.savez would date its members differently
    write_npz(second, synthetic(), compressed=compressed)
    assert first.read_bytes() == second.read_bytes()
    with np.load(first) as archive:
        assert_same({name: archive[name] for name in archive.files}, synthetic())


def test_invalid_attributes_write_nothing(tmp_path):
    bad = synthetic()
    bad["level"] = bad["level"].astype(np.int64)
    for write in (write_ply, write_npz):
        with pytest.raises(ValueError, match="'level'"):
            write(tmp_path / "frame", bad)
    assert listing(tmp_path) == []


# ------------------------------------------------------------------------------------------------------ checks


@pytest.mark.parametrize("name", ["position", "level", "copy_id", "age", "cloud_water"])
def test_mismatched_length_names_the_attribute(name):
    attributes = synthetic(6)
    attributes[name] = attributes[name][:-1]
    expected = "'level'" if name == "position" else repr(name)  # position sets n, the next one disagrees
    with pytest.raises(ValueError, match=expected):
        check_attributes(attributes)


@pytest.mark.parametrize("name, dtype", [("position", np.float64), ("level", np.int8), ("copy_id", np.int64),
                                         ("age", np.float64), ("cloud_water", np.float16),
                                         ("copy_id", np.dtype(">i4"))])
def test_wrong_dtype_names_the_attribute(name, dtype):
    attributes = synthetic()
    attributes[name] = attributes[name].astype(dtype)
    with pytest.raises(ValueError, match=f"'{name}' must have dtype"):
        check_attributes(attributes)


def test_other_attribute_errors():
    attributes = synthetic()
    assert check_attributes(attributes) == 7
    with pytest.raises(ValueError, match="'age' is missing"):
        check_attributes({k: v for k, v in attributes.items() if k != "age"})
    with pytest.raises(ValueError, match="unknown particle attribute 'velocity'"):
        check_attributes({**attributes, "velocity": attributes["position"]})
    with pytest.raises(ValueError, match="'position' must have shape"):
        check_attributes({**attributes, "position": attributes["position"].reshape(-1)[:7].copy()})
    with pytest.raises(ValueError, match="'age' must be a NumPy array"):
        check_attributes({**attributes, "age": attributes["age"].tolist()})
    with pytest.raises(ValueError, match="mapping"):
        check_attributes([attributes])


# ------------------------------------------------------------------------------------------------------ real frame


@pytest.fixture(scope="module")
def fig6(default_primitive_set):
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.scene import load_scene

    return HybridSimulation.build(load_scene("fig6"), primitive=default_primitive_set)


@needs_usd
def test_attributes_of_a_real_step_round_trip_through_every_format(fig6, tmp_path):
    sim = fig6
    step = sim.record.first_condensation_step + 40
    cloud = sim.step(step)
    attributes = step_attributes(cloud)
    n = cloud.n_particles
    assert n > 0 and check_attributes(attributes) == n
    assert attributes["position"] is cloud.positions
    np.testing.assert_array_equal(attributes["level"], sim.genealogy.level[attributes["copy_id"]])
    dt = sim.scene.atmosphere.dt_s
    t0 = sim.genealogy.t0[attributes["copy_id"]]
    np.testing.assert_allclose(attributes["age"], (step - t0) * dt, rtol=1e-6)
    assert attributes["age"].min() >= 0
    assert attributes["cloud_water"] is cloud.cloud_water

    assert_same(read_ply(write_ply(tmp_path / "f.ply", attributes)), attributes)
    assert_same(read_npz(write_npz(tmp_path / "f.npz", attributes)), attributes)
    later = {k: v.copy() for k, v in step_attributes(sim.step(step + 5)).items()}
    back = read_usd_points(write_usd_points(tmp_path / "f.usdc", [(step, attributes), (step + 5, later)]))
    assert_same(back[0][1], attributes)
    assert_same(back[1][1], later)
    # one file per frame, stitched into one stage that plays them as value clips
    frames = [write_usd_points(tmp_path / "usd" / f"p_{t}.usdc", [(t, a)]) for t, a in ((step, attributes),
                                                                                      (step + 5, later))]
    stitched = read_usd_points(stitch_usd_frames(tmp_path / "cloud.usda", frames, fps=12))
    assert [t for t, _ in stitched] == [step, step + 5]
    assert_same(stitched[0][1], attributes)
    assert_same(stitched[1][1], later)
