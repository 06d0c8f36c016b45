"""Picture and video outputs: PNG, OpenEXR, MP4, GIF, contact sheets; atomic writes and argument errors."""

import re
import shutil
import subprocess

import imageio_ffmpeg
import numpy as np
import pytest
from PIL import Image

from cumuliform.export import (
    atomic_path,
    contact_sheet,
    pick_contact_frames,
    read_exr,
    read_png,
    write_exr,
    write_gif,
    write_mp4,
    write_png,
)


def _rgb8(h=24, w=32, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _smooth_frames(n, h=32, w=48):
    """Distinct, codec-friendly frames: a gradient whose brightness rises with the frame index."""
    y, x = np.mgrid[0:h, 0:w]
    frames = []
    for i in range(n):
        base = np.stack([x * 200 / w, y * 200 / h, np.full((h, w), 40.0)], axis=-1)
        frames.append(np.clip(base + 5 * i, 0, 255).astype(np.uint8))
    return frames


def _leftovers(directory):
    """Hidden temp files our writers leave behind if they fail to clean up."""
    return sorted(p.name for p in directory.iterdir() if p.name.startswith("."))


def _mp4_info(path):
    """(frame count, (width, height), decoded frames), read back with imageio-ffmpeg's ffmpeg, no ffprobe.

    Not imageio_ffmpeg.read_frames: it leaves its pipes open (ResourceWarning)."""
    exe = imageio_ffmpeg.get_ffmpeg_exe()
    header = subprocess.run([exe, "-hide_banner", "-i", str(path)], capture_output=True, text=True).stderr
    w, h = map(int, re.search(r"Video:.*?, (\d+)x(\d+)[,\s]", header).groups())
    raw = subprocess.run(
        [exe, "-v", "error", "-i", str(path), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"], capture_output=True, check=True
    ).stdout
    decoded = list(np.frombuffer(raw, np.uint8).reshape(-1, h, w, 3))
    nframes, _ = imageio_ffmpeg.count_frames_and_secs(str(path))
    return nframes, (w, h), decoded


# --------------------------------------------------------------------------------------------------- PNG


def test_png_round_trip_exact(tmp_path):
    image = _rgb8(17, 23)
    out = write_png(tmp_path / "sub" / "a.png", image)
    assert out == tmp_path / "sub" / "a.png"
    back = read_png(out)
    assert back.dtype == np.uint8 and np.array_equal(back, image)
    with Image.open(out) as im:
        assert im.format == "PNG" and im.mode == "RGB"
    assert _leftovers(out.parent) == []


def test_png_non_contiguous_input(tmp_path):
    image = _rgb8(20, 30)[::2, ::3]
    assert np.array_equal(read_png(write_png(tmp_path / "a.png", image)), image)


@pytest.mark.parametrize(
    ("bad", "words"),
    [
        (np.zeros((4, 5), np.uint8), "shape"),
        (np.zeros((4, 5, 4), np.uint8), "shape"),
        (np.zeros((0, 5, 3), np.uint8), "shape"),
        (np.zeros((4, 5, 3), np.float32), "tone-map"),
        (np.zeros((4, 5, 3), np.uint16), "uint8"),
        ([[[0, 0, 0]]], "numpy array"),
    ],
)
def test_png_rejects_wrong_shape_or_dtype(tmp_path, bad, words):
    with pytest.raises(ValueError, match="rgb8") as err:
        write_png(tmp_path / "a.png", bad)
    assert words in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_png_failure_mid_write_keeps_earlier_file(tmp_path, monkeypatch):
    target = tmp_path / "a.png"
    good = _rgb8(8, 8, seed=1)
    write_png(target, good)
    before = target.read_bytes()

    def broken_save(self, fp, *args, **kwargs):
        fp.write(b"\x89PNG half a file")
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        write_png(target, _rgb8(8, 8, seed=2))
    assert target.read_bytes() == before
    assert _leftovers(tmp_path) == []


def test_png_failure_leaves_no_file(tmp_path, monkeypatch):
    monkeypatch.setattr(Image.Image, "save", lambda self, fp, *a, **k: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        write_png(tmp_path / "a.png", _rgb8())
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------- EXR


def test_exr_round_trip_float32_exact(tmp_path):
    hdr = (np.random.default_rng(3).random((13, 19, 3), dtype=np.float32) * 40.0 - 1.0).astype(np.float32)
    hdr[0, 0] = [1e-30, 3.0e5, 0.0]
    back = read_exr(write_exr(tmp_path / "a.exr", hdr))
    assert back.dtype == np.float32 and back.shape == hdr.shape
    assert np.array_equal(back, hdr)
    assert _leftovers(tmp_path) == []


def test_exr_round_trip_half(tmp_path):
    hdr = np.random.default_rng(4).random((9, 11, 3)) * 100.0 + 1e-3  # float64 in, half stored
    hdr[0, 0, 0] = 1e6  # beyond half range: clipped
    back = read_exr(write_exr(tmp_path / "a.exr", hdr, pixel_type="half"))
    assert back.dtype == np.float32
    assert back[0, 0, 0] == 65504.0
    mask = np.ones(hdr.shape, bool)
    mask[0, 0, 0] = False
    np.testing.assert_allclose(back[mask], hdr[mask], rtol=2.0**-11)
    half_size = (tmp_path / "a.exr").stat().st_size
    write_exr(tmp_path / "b.exr", hdr.astype(np.float32))
    assert half_size < (tmp_path / "b.exr").stat().st_size


@pytest.mark.parametrize(
    ("bad", "words"),
    [
        (np.zeros((4, 5, 3), np.uint8), "float dtype"),
        (np.zeros((4, 5), np.float32), "shape"),
        (np.full((4, 5, 3), np.nan, np.float32), "finite"),
        (np.full((4, 5, 3), np.inf, np.float32), "finite"),
    ],
)
def test_exr_rejects_bad_images(tmp_path, bad, words):
    with pytest.raises(ValueError, match="hdr") as err:
        write_exr(tmp_path / "a.exr", bad)
    assert words in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_exr_rejects_bad_pixel_type(tmp_path):
    with pytest.raises(ValueError, match="pixel_type"):
        write_exr(tmp_path / "a.exr", np.zeros((2, 2, 3), np.float32), pixel_type="double")


def test_exr_failure_mid_write_keeps_earlier_file(tmp_path, monkeypatch):
    import OpenEXR

    target = tmp_path / "a.exr"
    good = np.ones((4, 4, 3), np.float32)
    write_exr(target, good)
    before = target.read_bytes()

    class BrokenFile:
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def write(self, filename):
            with open(filename, "wb") as f:
                f.write(b"v/1\x01 torn")
            raise RuntimeError("killed")

    monkeypatch.setattr(OpenEXR, "File", BrokenFile)
    with pytest.raises(RuntimeError, match="killed"):
        write_exr(target, np.zeros((4, 4, 3), np.float32))
    assert target.read_bytes() == before
    assert _leftovers(tmp_path) == []


def test_atomic_path_suffix_and_cleanup(tmp_path):
    with atomic_path(tmp_path / "v.mp4") as temp:
        assert temp.parent == tmp_path and temp.name.startswith(".v.mp4.") and temp.suffix == ".mp4"
        assert temp.exists()
        temp.write_bytes(b"done")
    assert (tmp_path / "v.mp4").read_bytes() == b"done"
    with pytest.raises(ZeroDivisionError):
        with atomic_path(tmp_path / "v.mp4") as temp:
            temp.write_bytes(b"torn")
            1 / 0
    assert (tmp_path / "v.mp4").read_bytes() == b"done"
    assert _leftovers(tmp_path) == []


# --------------------------------------------------------------------------------------------------- MP4


def test_mp4_from_arrays(tmp_path):
    frames = _smooth_frames(7)
    out = write_mp4(frames, tmp_path / "anim.mp4", fps=24)
    data = out.read_bytes()
    assert len(data) > 0 and data[4:8] == b"ftyp"
    nframes, size, decoded = _mp4_info(out)
    assert nframes == 7 and size == (48, 32) and len(decoded) == 7
    # lossy, but the picture is the same: mean error of a few levels at crf 18
    for original, back in zip(frames, decoded):
        assert np.abs(original.astype(int) - back.astype(int)).mean() < 4
    assert _leftovers(tmp_path) == []


def test_mp4_streams_png_paths_and_generators(tmp_path):
    paths = [write_png(tmp_path / "frames" / f"f{i:04d}.png", f) for i, f in enumerate(_smooth_frames(5))]
    nframes, size, _ = _mp4_info(write_mp4(paths, tmp_path / "a.mp4", fps=12))
    assert (nframes, size) == (5, (48, 32))
    nframes, size, _ = _mp4_info(write_mp4((str(p) for p in paths), tmp_path / "b.mp4"))
    assert (nframes, size) == (5, (48, 32))


@pytest.mark.parametrize(("even", "size"), [("pad", (34, 18)), ("crop", (32, 16))])
def test_mp4_odd_size(tmp_path, even, size):
    frames = [f[:17, :33] for f in _smooth_frames(3)]
    nframes, got, decoded = _mp4_info(write_mp4(frames, tmp_path / "odd.mp4", even=even))
    assert nframes == 3 and got == size
    # the kept content is there: the pad repeats the edge, the crop drops it
    assert np.abs(decoded[0][:16, :32].astype(int) - frames[0][:16, :32].astype(int)).mean() < 4


def test_mp4_tiny_frame_padded(tmp_path):
    nframes, size, _ = _mp4_info(write_mp4([_rgb8(1, 1)] * 2, tmp_path / "px.mp4"))
    assert (nframes, size) == (2, (2, 2))


def test_mp4_failure_mid_stream_keeps_earlier_file(tmp_path):
    target = tmp_path / "anim.mp4"
    write_mp4(_smooth_frames(3), target)
    before = target.read_bytes()

    def frames():
        yield from _smooth_frames(3)
        raise RuntimeError("renderer crashed")

    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_mp4(frames(), target)
    assert target.read_bytes() == before
    assert _leftovers(tmp_path) == []
    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_mp4(frames(), tmp_path / "new.mp4")
    assert not (tmp_path / "new.mp4").exists() and _leftovers(tmp_path) == []

    def interrupted():
        yield from _smooth_frames(2)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):  # ffmpeg is killed, not waited for
        write_mp4(interrupted(), target)
    assert target.read_bytes() == before and _leftovers(tmp_path) == []


@pytest.mark.skipif(shutil.which("false") is None, reason="needs a 'false' command")
def test_mp4_ffmpeg_failure_is_an_error(tmp_path, monkeypatch):
    monkeypatch.setattr(imageio_ffmpeg, "get_ffmpeg_exe", lambda: shutil.which("false"))
    with pytest.raises(RuntimeError, match="ffmpeg failed"):
        write_mp4(_smooth_frames(2), tmp_path / "a.mp4")
    assert list(tmp_path.iterdir()) == []


def test_mp4_rejects_bad_frames_and_settings(tmp_path):
    with pytest.raises(ValueError, match=r"frames\[1\].*size"):
        write_mp4([_rgb8(8, 8), _rgb8(8, 10)], tmp_path / "a.mp4")
    with pytest.raises(ValueError, match=r"frames\[0\].*uint8"):
        write_mp4([np.zeros((8, 8, 3), np.float32)], tmp_path / "a.mp4")
    with pytest.raises(ValueError, match=r"frames\[0\].*could not be read"):
        write_mp4([tmp_path / "missing.png"], tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="at least one frame"):
        write_mp4([], tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="fps"):
        write_mp4([_rgb8()], tmp_path / "a.mp4", fps=0)
    with pytest.raises(ValueError, match="crf"):
        write_mp4([_rgb8()], tmp_path / "a.mp4", crf=60)
    with pytest.raises(ValueError, match="preset"):
        write_mp4([_rgb8()], tmp_path / "a.mp4", preset="warp")
    with pytest.raises(ValueError, match="even"):
        write_mp4([_rgb8()], tmp_path / "a.mp4", even="stretch")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------- GIF


def test_gif_frames_downscaled(tmp_path):
    frames = _smooth_frames(6, h=40, w=120)
    out = write_gif(frames, tmp_path / "a.gif", fps=10, max_width=60)
    with Image.open(out) as im:
        assert im.format == "GIF" and im.n_frames == 6 and im.size == (60, 20)
        assert im.info["duration"] == 100 and im.info["loop"] == 0
        im.seek(5)
        last = np.asarray(im.convert("RGB")).astype(int)
    small = np.asarray(Image.fromarray(frames[5]).resize((60, 20), Image.Resampling.LANCZOS)).astype(int)
    # dithered to one shared palette: compare 4x4 block averages, not single pixels
    blocks = lambda a: a.reshape(5, 4, 15, 4, 3).mean(axis=(1, 3))  # noqa: E731
    assert np.abs(blocks(last) - blocks(small)).mean() < 6
    assert _leftovers(tmp_path) == []


def test_gif_from_paths_full_size(tmp_path):
    paths = [write_png(tmp_path / f"f{i}.png", f) for i, f in enumerate(_smooth_frames(3))]
    with Image.open(write_gif(paths, tmp_path / "a.gif", fps=12, max_width=None)) as im:
        assert im.n_frames == 3 and im.size == (48, 32)


def test_gif_failure_keeps_earlier_file(tmp_path):
    target = tmp_path / "a.gif"
    write_gif(_smooth_frames(2), target)
    before = target.read_bytes()
    with pytest.raises(ValueError, match=r"frames\[2\]"):
        write_gif(_smooth_frames(2) + [np.zeros((4, 4, 3), np.float64)], target)
    with pytest.raises(ValueError, match="fps"):
        write_gif(_smooth_frames(2), target, fps=60)
    with pytest.raises(ValueError, match="max_width"):
        write_gif(_smooth_frames(2), target, max_width=0)
    assert target.read_bytes() == before and _leftovers(tmp_path) == []


# --------------------------------------------------------------------------------------------------- contact sheet


def test_contact_sheet_layout_and_labels(tmp_path):
    images = [np.full((30, 40, 3), 60 + 30 * i, np.uint8) for i in range(6)]
    steps = [200, 380, 430, 500, 550, 612]
    labelled = contact_sheet(images, steps, tmp_path / "sheet.png", columns=3, font_size=12)
    blank = contact_sheet(images, [""] * 6, tmp_path / "blank.png", columns=3, font_size=12)
    a, b = read_png(labelled), read_png(blank)
    gap, strip = 2, round(1.6 * 12)
    assert a.shape == b.shape == (2 * (30 + strip) + 3 * gap, 3 * 40 + 4 * gap, 3)
    assert not np.array_equal(a, b)
    for i, image in enumerate(images):  # the pictures are in place, the labels below them
        r, c = divmod(i, 3)
        x, y = gap + c * (40 + gap), gap + r * (30 + strip + gap)
        assert np.array_equal(a[y : y + 30, x : x + 40], image)
        label_a, label_b = a[y + 30 : y + 30 + strip, x : x + 40], b[y + 30 : y + 30 + strip, x : x + 40]
        assert (label_b == 255).all() and (label_a < 128).any()
    assert _leftovers(tmp_path) == []


def test_contact_sheet_one_row_strings_paths_and_no_labels(tmp_path):
    paths = [write_png(tmp_path / f"f{i}.png", _rgb8(60, 80, seed=i)) for i in range(4)]
    sheet = read_png(contact_sheet(paths, ["step 1", "b", "c", "d"], tmp_path / "s.png", cell_width=40))
    gap, font = 2, 12
    assert sheet.shape == (30 + round(1.6 * font) + 2 * gap, 4 * 40 + 5 * gap, 3)  # 4 images: one row of 4
    bare = read_png(contact_sheet(paths, None, tmp_path / "bare.png"))
    assert bare.shape == (60 + 2 * 2, 4 * 80 + 5 * 2, 3)


def test_contact_sheet_errors(tmp_path):
    images = [_rgb8()] * 3
    with pytest.raises(ValueError, match="labels"):
        contact_sheet(images, [1, 2], tmp_path / "s.png")
    with pytest.raises(ValueError, match="labels"):
        contact_sheet(images, [1, 2, 3.5], tmp_path / "s.png")
    with pytest.raises(ValueError, match=r"images\[1\]"):
        contact_sheet([_rgb8(), _rgb8(10, 10)], None, tmp_path / "s.png")
    with pytest.raises(ValueError, match=r"images\[0\].*uint8"):
        contact_sheet([np.zeros((4, 4, 3))], None, tmp_path / "s.png")
    with pytest.raises(ValueError, match="columns"):
        contact_sheet(images, None, tmp_path / "s.png", columns=0)
    with pytest.raises(ValueError, match="at least one"):
        contact_sheet([], [], tmp_path / "s.png")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------- frame choice


def test_pick_contact_frames_preferred_maps_to_nearest():
    paper = [200, 380, 430, 500, 550, 612]
    assert pick_contact_frames(range(613), preferred=paper) == paper
    assert pick_contact_frames(range(0, 613, 10), preferred=paper) == [200, 380, 430, 500, 550, 610]
    assert pick_contact_frames([0, 10, 20], preferred=[15]) == [10]  # a tie goes to the earlier step
    assert pick_contact_frames([100, 300], preferred=[5, 10, 999]) == [100, 300]  # duplicates shown once
    assert pick_contact_frames(np.arange(5), preferred=np.array([2])) == [2]


def test_pick_contact_frames_evenly_spaced_ending_at_last():
    assert pick_contact_frames(range(613)) == [102, 204, 306, 408, 510, 612]
    assert pick_contact_frames(range(0, 613, 4), count=3, preferred=()) == [204, 408, 612]
    assert pick_contact_frames([5, 3, 3, 9]) == [3, 5, 9]
    assert pick_contact_frames(range(7)) == [1, 2, 3, 4, 5, 6]
    assert pick_contact_frames([42], count=1) == [42]


def test_pick_contact_frames_errors():
    with pytest.raises(ValueError, match="steps_available"):
        pick_contact_frames([])
    with pytest.raises(ValueError, match="steps_available"):
        pick_contact_frames([1.5])
    with pytest.raises(ValueError, match="count"):
        pick_contact_frames([1, 2], count=0)
    with pytest.raises(ValueError, match="preferred"):
        pick_contact_frames([1, 2], preferred=[-1])
