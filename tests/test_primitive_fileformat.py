"""Tests of the .cfprim file format: exact round trips, the layout, every read failure, atomic writes."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cumuliform.primitive import fileformat
from cumuliform.primitive.fileformat import (
    FORMAT_VERSION,
    SUFFIX,
    PrimitiveFileError,
    read_primitive,
    write_primitive,
)
from cumuliform.primitive.primitive_set import PrimitiveSet

N_FRAMES, N_PARTICLES = 5, 40


def make_primitive(seed: int = 0, n_frames: int = N_FRAMES, n_particles: int = N_PARTICLES) -> PrimitiveSet:
    """A small synthetic primitive with the real invariants: birth order, NaN before birth."""
    rng = np.random.default_rng(seed)
    birth = np.sort(rng.integers(0, n_frames, n_particles)).astype(np.int32)
    birth[0] = 0
    alive = np.arange(n_frames)[:, None] >= birth[None, :]
    positions = rng.normal(size=(n_frames, n_particles, 3)).astype(np.float32)
    cloud_water = rng.uniform(0, 2e-3, size=(n_frames, n_particles)).astype(np.float32)
    temperature = rng.uniform(250, 300, size=(n_frames, n_particles)).astype(np.float32)
    positions[~alive] = np.nan
    cloud_water[~alive] = np.nan
    temperature[~alive] = np.nan
    return PrimitiveSet(
        positions=positions,
        cloud_water=cloud_water,
        temperature=temperature,
        birth_frame=birth,
        frame_dt_s=0.25,
        params={"seed": seed, "buoyancy": 1.5, "name": "düsseldorf", "nested": {"list": [1, 2, 3]}},
        stats={"steps": 123, "density_error": [0.01, 0.02], "wall_s": 1.25},
        units="m",
    )


@pytest.fixture
def written(tmp_path: Path) -> tuple[Path, PrimitiveSet]:
    primitive = make_primitive()
    return write_primitive(tmp_path / f"cloud{SUFFIX}", primitive), primitive


def assert_same(actual: PrimitiveSet, expected: PrimitiveSet) -> None:
    for name in ("positions", "cloud_water", "temperature", "birth_frame"):
        np.testing.assert_array_equal(getattr(actual, name), getattr(expected, name), err_msg=name)
    assert actual.frame_dt_s == expected.frame_dt_s
    assert actual.params == expected.params
    assert actual.stats == expected.stats
    assert actual.units == expected.units


def split_file(path: Path) -> tuple[int, dict[str, Any], bytes]:
    """(version, header, bytes after the header) of a file, parsed independently of the module."""
    raw = path.read_bytes()
    magic, version, header_len = struct.unpack_from("<8sII", raw)
    assert magic == fileformat.MAGIC
    return version, json.loads(raw[16 : 16 + header_len]), raw[16 + header_len :]


def rebuild(path: Path, header: dict[str, Any] | bytes, version: int = FORMAT_VERSION) -> None:
    """Rewrite a file with a different header but the same data offsets and a correct checksum.

    So a header test isolates the header defect rather than also tripping the checksum.
    """
    raw = path.read_bytes()
    header_len = struct.unpack_from("<I", raw, 12)[0]
    data_start = json.loads(raw[16 : 16 + header_len])["arrays"]["positions"]["offset"]
    blob = header if isinstance(header, bytes) else json.dumps(header).encode()
    assert 16 + len(blob) <= data_start, "test header must fit before the data"
    body = struct.pack("<8sII", fileformat.MAGIC, version, len(blob)) + blob
    body += b"\x00" * (data_start - len(body)) + raw[data_start:-32]
    path.write_bytes(body + hashlib.blake2b(body, digest_size=32).digest())


def read_error(path: Path, **kwargs: Any) -> str:
    with pytest.raises(PrimitiveFileError) as info:
        read_primitive(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message and "\r" not in message, message
    assert str(path) in message, message
    return message


# ------------------------------------------------------------------------------------------ round trip


def test_round_trip_is_exact(written: tuple[Path, PrimitiveSet]) -> None:
    path, primitive = written
    assert path.exists() and path.suffix == SUFFIX
    back = read_primitive(path)
    assert_same(back, primitive)
    assert np.isnan(back.positions).any(), "the fixture should exercise NaN before birth"
    assert back.positions.dtype == np.float32 and back.birth_frame.dtype == np.int32
    np.testing.assert_array_equal(back.counts(), primitive.counts())
    np.testing.assert_array_equal(back.frame_positions(2), primitive.frame_positions(2))


def test_arrays_are_read_only_memmaps(written: tuple[Path, PrimitiveSet]) -> None:
    back = read_primitive(written[0])
    for name in ("positions", "cloud_water", "temperature", "birth_frame"):
        arr = getattr(back, name)
        assert isinstance(arr, np.memmap), name
        assert arr.mode == "r" and not arr.flags.writeable, name
    with pytest.raises(ValueError):
        back.positions[0, 0, 0] = 1.0


def test_layout_header_alignment_and_checksum(written: tuple[Path, PrimitiveSet]) -> None:
    path, primitive = written
    raw = path.read_bytes()
    version, header, _ = split_file(path)
    assert version == FORMAT_VERSION == header["format_version"] == 1
    assert header["n_frames"] == N_FRAMES and header["n_particles"] == N_PARTICLES
    assert header["frame_dt_s"] == 0.25 and header["units"] == "m"
    assert header["params"] == primitive.params and header["stats"] == primitive.stats
    shapes = {
        "positions": [N_FRAMES, N_PARTICLES, 3],
        "cloud_water": [N_FRAMES, N_PARTICLES],
        "temperature": [N_FRAMES, N_PARTICLES],
        "birth_frame": [N_PARTICLES],
    }
    for name, shape in shapes.items():
        entry = header["arrays"][name]
        assert entry["shape"] == shape
        assert entry["offset"] % 64 == 0
        dtype = np.dtype(entry["dtype"])
        assert dtype.byteorder in "<|" or (dtype.byteorder == "=" and np.little_endian)
        count = int(np.prod(shape))
        stored = np.frombuffer(raw, dtype=dtype, count=count, offset=entry["offset"]).reshape(shape)
        np.testing.assert_array_equal(stored, getattr(primitive, name))
    trailer = header["checksum"]["offset"]
    assert len(raw) == trailer + 32
    assert raw[trailer:] == hashlib.blake2b(raw[:trailer], digest_size=32).digest()


def test_converts_dtypes_and_byte_order(tmp_path: Path) -> None:
    primitive = make_primitive()
    wide = PrimitiveSet(
        positions=primitive.positions.astype(np.float64),
        cloud_water=primitive.cloud_water.astype(">f4"),
        temperature=primitive.temperature.astype(np.float64),
        birth_frame=primitive.birth_frame.astype(np.int64),
        frame_dt_s=np.float64(0.25),
        params=primitive.params,
        stats={"steps": np.int64(123), "wall_s": np.float32(1.25)},
    )
    back = read_primitive(write_primitive(tmp_path / "wide.cfprim", wide))
    np.testing.assert_array_equal(back.positions, primitive.positions)
    np.testing.assert_array_equal(back.cloud_water, primitive.cloud_water)
    np.testing.assert_array_equal(back.birth_frame, primitive.birth_frame)
    assert back.birth_frame.dtype == np.int32 and back.cloud_water.dtype == np.dtype("<f4")
    assert back.stats == {"steps": 123, "wall_s": 1.25}


def test_streamed_write_and_verify_with_tiny_chunks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Force many chunks so the streaming paths (not just the single-chunk case) are exercised."""
    monkeypatch.setattr(fileformat, "_CHUNK_BYTES", 100)
    primitive = make_primitive(seed=3)
    path = write_primitive(tmp_path / "small-chunks.cfprim", primitive)
    assert_same(read_primitive(path), primitive)
    raw = bytearray(path.read_bytes())
    raw[-40] ^= 0x01  # last byte of the data, in the final chunk
    path.write_bytes(bytes(raw))
    assert "checksum mismatch" in read_error(path)


def test_verify_false_skips_checksum(written: tuple[Path, PrimitiveSet]) -> None:
    path, primitive = written
    raw = bytearray(path.read_bytes())
    raw[-1] ^= 0xFF  # only the stored digest is damaged; the data is intact
    path.write_bytes(bytes(raw))
    assert_same(read_primitive(path, verify=False), primitive)
    assert "checksum mismatch" in read_error(path)


def test_overwrite_str_path_and_parent_creation(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "cloud.cfprim"
    first, second = make_primitive(seed=1), make_primitive(seed=2, n_frames=3, n_particles=7)
    assert write_primitive(str(target), first) == target
    held = read_primitive(target)  # a live memmap of the old file must survive the replacement
    write_primitive(target, second)
    assert_same(read_primitive(target), second)
    assert_same(held, first)
    assert sorted(p.name for p in target.parent.iterdir()) == ["cloud.cfprim"]


def test_error_is_picklable(tmp_path: Path) -> None:
    with pytest.raises(PrimitiveFileError) as info:
        read_primitive(tmp_path / "nope.cfprim")
    clone = pickle.loads(pickle.dumps(info.value))
    assert str(clone) == str(info.value) and clone.path == info.value.path
    assert isinstance(clone, ValueError)


# ------------------------------------------------------------------------------------- read failures


def test_missing_file(tmp_path: Path) -> None:
    assert "no such file" in read_error(tmp_path / "missing.cfprim")


def test_directory(tmp_path: Path) -> None:
    assert "directory" in read_error(tmp_path)


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.cfprim"
    path.touch()
    assert "empty" in read_error(path)


@pytest.mark.parametrize(
    "content",
    [
        b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(64),
        b"positions,cloud_water,temperature\n1,2,3\n",
        b"x",
    ],
    ids=["png", "text", "one-byte"],
)
def test_foreign_file(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "foreign.cfprim"
    path.write_bytes(content)
    assert "not a cumuliform primitive file" in read_error(path)


def test_newer_format_version(written: tuple[Path, PrimitiveSet]) -> None:
    path, _ = written
    raw = bytearray(path.read_bytes())
    struct.pack_into("<I", raw, 8, FORMAT_VERSION + 1)
    path.write_bytes(bytes(raw))
    message = read_error(path)
    assert f"written by a newer cumuliform, format version {FORMAT_VERSION + 1}, this one reads up to 1" in message


def test_format_version_zero(written: tuple[Path, PrimitiveSet]) -> None:
    path, _ = written
    raw = bytearray(path.read_bytes())
    struct.pack_into("<I", raw, 8, 0)
    path.write_bytes(bytes(raw))
    assert "unsupported format version 0" in read_error(path)


@pytest.mark.parametrize("keep", [5, 12, 100, "half", -1])
def test_truncated(written: tuple[Path, PrimitiveSet], keep: int | str) -> None:
    path, _ = written
    raw = path.read_bytes()
    cut = len(raw) // 2 if keep == "half" else keep
    path.write_bytes(raw[:cut])
    assert "truncated" in read_error(path)


def test_trailing_garbage(written: tuple[Path, PrimitiveSet]) -> None:
    path, _ = written
    path.write_bytes(path.read_bytes() + b"junk")
    assert "unexpected bytes after the checksum" in read_error(path)


def test_implausible_header_length(written: tuple[Path, PrimitiveSet]) -> None:
    path, _ = written
    raw = bytearray(path.read_bytes())
    struct.pack_into("<I", raw, 12, 0xFFFFFFFF)
    path.write_bytes(bytes(raw))
    assert "header length" in read_error(path)


def test_header_not_json(written: tuple[Path, PrimitiveSet]) -> None:
    path, _ = written
    rebuild(path, b'{"format_version": 1, "n_frames": ')
    assert "header is not valid JSON" in read_error(path)


def test_header_not_utf8(written: tuple[Path, PrimitiveSet]) -> None:
    path, _ = written
    rebuild(path, b'{"units": "\xff\xfe"}')
    assert "not valid UTF-8" in read_error(path)


def test_header_not_object(written: tuple[Path, PrimitiveSet]) -> None:
    path, _ = written
    rebuild(path, b"[1, 2, 3]")
    assert "expected an object" in read_error(path)


@pytest.mark.parametrize("key", ["n_frames", "arrays", "checksum", "frame_dt_s"])
def test_header_missing_key(written: tuple[Path, PrimitiveSet], key: str) -> None:
    path, _ = written
    _, header, _ = split_file(path)
    del header[key]
    rebuild(path, header)
    message = read_error(path)
    assert "missing keys" in message and key in message


def _mutate(header: dict[str, Any], case: str) -> str:
    """Apply one header defect and return a fragment the error message must contain."""
    arrays = header["arrays"]
    if case == "shape":
        arrays["positions"]["shape"] = [N_FRAMES, N_PARTICLES, 4]
        return "positions has shape"
    if case == "count":
        header["n_particles"] = N_PARTICLES + 1
        return "has shape"
    if case == "dtype":
        arrays["temperature"]["dtype"] = "<f8"
        return "temperature has dtype"
    if case == "misaligned":
        arrays["cloud_water"]["offset"] += 4
        return "cloud_water has offset"
    if case == "overlap":
        arrays["temperature"]["offset"] = arrays["cloud_water"]["offset"]
        return "overlap"
    if case == "array_missing":
        del arrays["birth_frame"]
        return "header arrays are"
    if case == "version_disagrees":
        header["format_version"] = 7
        return "disagrees"
    if case == "dt":
        header["frame_dt_s"] = -1.0
        return "frame_dt_s"
    if case == "algorithm":
        header["checksum"]["algorithm"] = "crc32"
        return "checksum"
    raise AssertionError(case)


@pytest.mark.parametrize(
    "case",
    ["shape", "count", "dtype", "misaligned", "overlap", "array_missing", "version_disagrees", "dt", "algorithm"],
)
def test_header_wrong_contents(written: tuple[Path, PrimitiveSet], case: str) -> None:
    path, _ = written
    _, header, _ = split_file(path)
    fragment = _mutate(header, case)
    rebuild(path, header)
    assert fragment in read_error(path)


@pytest.mark.parametrize("where", ["positions", "birth_frame", "header", "padding"])
def test_checksum_mismatch_on_one_flipped_byte(written: tuple[Path, PrimitiveSet], where: str) -> None:
    path, _ = written
    _, header, _ = split_file(path)
    offsets = {
        "positions": header["arrays"]["positions"]["offset"] + 17,
        "birth_frame": header["arrays"]["birth_frame"]["offset"] + 2,
        "padding": header["arrays"]["positions"]["offset"] - 1,
    }
    raw = bytearray(path.read_bytes())
    if where == "header":
        # Change a digit in the params so the header stays valid JSON and only the checksum can notice.
        pos = raw.index(b'"buoyancy": 1.5') + len(b'"buoyancy": 1.')
        raw[pos] = ord("7")
    else:
        raw[offsets[where]] ^= 0x10
    path.write_bytes(bytes(raw))
    assert "checksum mismatch" in read_error(path)


def test_bad_birth_frame_caught_without_verify(written: tuple[Path, PrimitiveSet]) -> None:
    path, _ = written
    _, header, _ = split_file(path)
    raw = bytearray(path.read_bytes())
    struct.pack_into("<i", raw, header["arrays"]["birth_frame"]["offset"], N_FRAMES + 3)
    path.write_bytes(bytes(raw))
    assert "birth_frame" in read_error(path, verify=False)


# ---------------------------------------------------------------------------------- write validation


def _bad(case: str) -> PrimitiveSet:
    p = make_primitive()
    if case == "positions":
        p.positions = p.positions[..., :2]
    elif case == "cloud_water":
        p.cloud_water = p.cloud_water[:, :-1]
    elif case == "temperature":
        p.temperature = p.temperature[:-1]
    elif case == "birth_frame":
        p.birth_frame = p.birth_frame[:-1]
    elif case == "birth_frame-order":
        p.birth_frame = p.birth_frame[::-1].copy()
    elif case == "birth_frame-negative":
        p.birth_frame = p.birth_frame - 1
    elif case == "birth_frame-too-late":
        p.birth_frame = p.birth_frame + N_FRAMES
    elif case == "birth_frame-float":
        p.birth_frame = p.birth_frame.astype(np.float32)
    elif case == "temperature-complex":
        p.temperature = p.temperature.astype(np.complex64)
    elif case == "cloud_water-strings":
        p.cloud_water = p.cloud_water.astype(str)
    elif case == "frame_dt_s":
        p.frame_dt_s = 0.0
    elif case == "params":
        p.params = {"callback": object()}
    elif case == "stats":
        p.stats = {"array": np.zeros(3)}
    elif case == "units":
        p.units = None  # type: ignore[assignment]
    else:
        raise AssertionError(case)
    return p


@pytest.mark.parametrize(
    "case",
    [
        "positions",
        "cloud_water",
        "temperature",
        "birth_frame",
        "birth_frame-order",
        "birth_frame-negative",
        "birth_frame-too-late",
        "birth_frame-float",
        "temperature-complex",
        "cloud_water-strings",
        "frame_dt_s",
        "params",
        "stats",
        "units",
    ],
)
def test_write_validation_names_the_field(tmp_path: Path, case: str) -> None:
    path = tmp_path / "bad.cfprim"
    with pytest.raises(ValueError) as info:
        write_primitive(path, _bad(case))
    assert case.split("-")[0] in str(info.value)
    assert not isinstance(info.value, PrimitiveFileError)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------- atomicity


def _fail_on_second_array(monkeypatch: pytest.MonkeyPatch, exc: BaseException) -> None:
    real = fileformat._write_array
    calls = []

    def flaky(*args: Any) -> None:
        calls.append(1)
        if len(calls) == 2:
            raise exc
        real(*args)

    monkeypatch.setattr(fileformat, "_write_array", flaky)


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_failed_write_leaves_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, exc: BaseException) -> None:
    target = tmp_path / "out" / "cloud.cfprim"
    _fail_on_second_array(monkeypatch, exc)
    with pytest.raises(type(exc)):
        write_primitive(target, make_primitive())
    assert not target.exists()
    assert list(target.parent.iterdir()) == []


def test_failed_write_keeps_previous_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "cloud.cfprim"
    good = make_primitive(seed=1)
    write_primitive(target, good)
    before = target.read_bytes()
    _fail_on_second_array(monkeypatch, OSError(5, "I/O error"))
    with pytest.raises(OSError):
        write_primitive(target, make_primitive(seed=2))
    assert target.read_bytes() == before
    assert_same(read_primitive(target), good)
    assert [p.name for p in tmp_path.iterdir()] == ["cloud.cfprim"]


def test_failed_replace_keeps_previous_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "cloud.cfprim"
    write_primitive(target, make_primitive(seed=1))
    before = target.read_bytes()

    def refuse(src: Any, dst: Any) -> None:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(fileformat.os, "replace", refuse)
    with pytest.raises(PermissionError):
        write_primitive(target, make_primitive(seed=2))
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cloud.cfprim"]


def test_killed_write_leaves_only_an_invalid_temp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Simulate a kill mid-write: the partial data sits under a hidden temp name and is not valid."""
    target = tmp_path / "cloud.cfprim"
    seen: dict[str, Path] = {}
    real_write_array = fileformat._write_array

    def snapshot_then_die(f: Any, *args: Any) -> None:
        real_write_array(f, *args)
        f.flush()
        (temp,) = [p for p in tmp_path.iterdir() if p.name != "partial.bin"]
        seen["temp"] = temp
        (tmp_path / "partial.bin").write_bytes(temp.read_bytes())
        raise SystemExit("killed")

    monkeypatch.setattr(fileformat, "_write_array", snapshot_then_die)
    with pytest.raises(SystemExit):
        write_primitive(target, make_primitive())
    temp = seen["temp"]
    assert temp.parent == tmp_path and temp.name != target.name and temp.name.startswith(".")
    assert not temp.name.endswith(SUFFIX)
    assert not target.exists() and not temp.exists()
    # Had the process really died, this partial temp would remain: the reader must reject it.
    assert "truncated" in read_error(tmp_path / "partial.bin")


def test_written_file_mode_honours_umask(tmp_path: Path) -> None:
    if os.name != "posix":
        pytest.skip("POSIX permissions")
    old = os.umask(0o022)
    try:
        path = write_primitive(tmp_path / "cloud.cfprim", make_primitive())
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644


def test_the_file_records_the_sounding_and_reads_files_from_before_humidity_profiles(tmp_path: Path) -> None:
    """Format 1 needs no new version: the sounding lives in the header's params. A file written before
    soundings had humidity profiles (one relative humidity, no name) still reads and its params still parse."""
    from cumuliform.primitive.params import PrimitiveParams
    from cumuliform.primitive.species import species_params

    params = species_params("cumulonimbus")
    primitive = make_primitive()
    primitive.params = params.to_dict()
    path = write_primitive(tmp_path / f"cb{SUFFIX}", primitive)
    stored = read_primitive(path)
    assert PrimitiveParams.from_dict(stored.params) == params
    assert stored.params["sounding"]["name"].startswith("Weisman-Klemp")
    assert len(stored.params["sounding"]["relative_humidity"]) == len(params.sounding.heights_m)

    old = PrimitiveParams().to_dict()
    for key in ("source_core_excess_K", "source_duration_s"):
        del old[key]
    del old["sounding"]["name"]
    primitive.params = old
    stored = read_primitive(write_primitive(tmp_path / f"old{SUFFIX}", primitive))
    assert FORMAT_VERSION == 1
    assert PrimitiveParams.from_dict(stored.params).sounding.relative_humidity == 0.6
