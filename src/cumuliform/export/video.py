"""Animations of rendered frames: H.264 MP4 (ffmpeg from ``imageio-ffmpeg``) and animated GIF (Pillow).

Frames are 8-bit sRGB: ``(h, w, 3)`` uint8 arrays or paths of PNG files (see ``cumuliform.export.images``),
given as any iterable, so a generator or a list of paths streams the animation one frame at a time and memory
never holds all of it (the GIF holds its downscaled frames, see ``write_gif``). All frames must have the size
of the first. Outputs are atomic: written under a hidden temp name in the same directory and renamed when
complete, so a killed or failed run leaves the earlier file (or none) and no temp file.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import tempfile
from collections.abc import Iterable
from itertools import chain
from pathlib import Path
from typing import Literal

import numpy as np
from PIL import Image

from cumuliform.atomic import atomic_output
from cumuliform.atomic import atomic_path
from cumuliform.export.images import ImageSource, load_rgb8
from cumuliform.validation import as_int, as_real

__all__ = ["write_mp4", "write_gif", "even_size"]

_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")


def even_size(width: int, height: int, even: Literal["pad", "crop"] = "pad") -> tuple[int, int]:
    """The even ``(width, height)`` an MP4 of ``width`` x ``height`` frames gets (yuv420p needs even sizes)."""
    if even == "pad":
        return width + width % 2, height + height % 2
    return max(width - width % 2, 2), max(height - height % 2, 2)


def _make_even(frame: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Pad (repeating the last row/column) or crop (dropping it) ``frame`` to ``size`` = (width, height)."""
    h, w = frame.shape[:2]
    width, height = size
    if (w, h) == (width, height):
        return frame
    frame = frame[: min(h, height), : min(w, width)]
    pad_h, pad_w = height - frame.shape[0], width - frame.shape[1]
    if pad_h or pad_w:
        frame = np.pad(frame, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")
    return np.ascontiguousarray(frame)


def _frames(frames: Iterable[ImageSource]):
    """(index, checked uint8 frame) for each frame, all the size of the first; ValueError if none."""
    iterator = iter(frames)
    try:
        first = next(iterator)
    except StopIteration:
        raise ValueError("frames must hold at least one frame") from None
    shape = None
    for i, source in enumerate(chain([first], iterator)):
        frame = load_rgb8(f"frames[{i}]", source)
        if shape is None:
            shape = frame.shape
        elif frame.shape != shape:
            h, w = frame.shape[:2]
            raise ValueError(
                f"frames[{i}] has size {w}x{h}, frames[0] {shape[1]}x{shape[0]}: all must have the same size"
            )
        yield i, frame


def write_mp4(
    frames: Iterable[ImageSource],
    path: str | os.PathLike[str],
    fps: float = 24,
    *,
    crf: int = 18,
    preset: str = "medium",
    even: Literal["pad", "crop"] = "pad",
) -> Path:
    """Encode 8-bit sRGB frames (arrays or PNG paths, streamed) as an H.264 MP4 for ordinary players; atomic.

    * ``fps``: frames per second, in [0.001, 1000].
    * ``crf``: x264 constant rate factor, the quality setting: 0 (lossless luma) .. 51 (worst); 18 (default) is
      close to visually lossless, 23 is x264's default, each +6 about halves the size.
    * ``preset``: x264 speed/size trade-off, ``"ultrafast"`` .. ``"veryslow"`` (default ``"medium"``).
    * ``even``: yuv420p needs an even width and height. ``"pad"`` (default) repeats the last row/column of an
      odd-sized frame (content kept, one pixel added); ``"crop"`` drops it.

    The video is ``libx264``, pixel format ``yuv420p``, BT.709 matrix (tagged BT.709 primaries and transfer,
    limited range), ``+faststart`` (index first, plays while downloading), no audio. ffmpeg is the binary that
    ``imageio-ffmpeg`` ships. A failing ffmpeg raises RuntimeError with its error output.
    """
    import imageio_ffmpeg

    fps = as_real("fps", fps, 1e-3, 1000.0)
    crf = as_int("crf", crf, 0, 51)
    if preset not in _PRESETS:
        raise ValueError(f"preset must be one of {', '.join(_PRESETS)}, got {preset!r}")
    if even not in ("pad", "crop"):
        raise ValueError(f"even must be 'pad' or 'crop', got {even!r}")

    stream = _frames(frames)
    _, first = next(stream)
    h, w = first.shape[:2]
    if even == "crop" and (w < 2 or h < 2):
        raise ValueError(f"frames of size {w}x{h} cannot be cropped to an even size: use even='pad'")
    size = even_size(w, h, even)

    exe = imageio_ffmpeg.get_ffmpeg_exe()
    with atomic_path(path, ".mp4") as temp, tempfile.TemporaryFile() as log:
        cmd = [
            exe, "-y", "-hide_banner", "-nostdin", "-loglevel", "error",
            "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{size[0]}x{size[1]}", "-r", repr(fps), "-i", "-",
            "-an", "-c:v", "libx264", "-preset", preset, "-crf", str(crf),
            "-vf", "scale=out_color_matrix=bt709:out_range=tv,format=yuv420p,"
            "setparams=colorspace=bt709:color_primaries=bt709:color_trc=bt709:range=tv", "-pix_fmt", "yuv420p",
            "-colorspace", "bt709", "-color_primaries", "bt709", "-color_trc", "bt709", "-color_range", "tv",
            "-movflags", "+faststart", "-f", "mp4", os.fspath(temp),
        ]  # fmt: skip
        process = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=log)
        broken = False
        try:
            try:
                for _, frame in chain([(0, first)], stream):
                    process.stdin.write(np.ascontiguousarray(_make_even(frame, size)).data)
                process.stdin.close()
            except BrokenPipeError:  # ffmpeg quit before reading every frame: its log says why
                broken = True
                with contextlib.suppress(OSError):
                    process.stdin.close()
            code = process.wait()
        except BaseException:
            process.kill()
            process.wait()
            with contextlib.suppress(OSError):
                process.stdin.close()
            raise
        if code != 0 or broken:
            log.seek(0)
            message = log.read().decode(errors="replace").strip()[-2000:]
            raise RuntimeError(f"ffmpeg failed (exit status {code}) writing {os.fspath(path)!r}: {message}")
    return Path(path)


def write_gif(
    frames: Iterable[ImageSource],
    path: str | os.PathLike[str],
    fps: float = 12,
    max_width: int | None = 480,
    *,
    loop: int = 0,
) -> Path:
    """Write 8-bit sRGB frames (arrays or PNG paths) as an animated GIF, downscaled for size; atomic.

    * ``fps``: in [0.001, 50]; GIF delays are whole centiseconds, so the delay is ``round(100 / fps)`` cs
      (browsers slow delays under 2 cs down, hence the bound).
    * ``max_width``: frames wider than this are scaled down to it (aspect kept, Lanczos); ``None``: full size.
    * ``loop``: the GIF's (NETSCAPE) loop count as Pillow writes it; 0 (default) loops forever.

    One 256-colour palette for the whole animation (median cut over up to 16 frames spread through it), with
    Floyd-Steinberg dithering, so colours do not flicker from frame to frame. Pillow merges identical
    consecutive frames into one longer one (playing time is kept, the frame count drops). The downscaled
    frames are held in memory (e.g. 480x270: 130 kB each); subsample long animations (``paths[::2]``).
    """
    fps = as_real("fps", fps, 1e-3, 50.0)
    if max_width is not None:
        max_width = as_int("max_width", max_width, low=1)
    loop = as_int("loop", loop, low=0, high=65535)
    delay_ms = 10 * max(2, round(100 / fps))

    small = []
    for _, frame in _frames(frames):
        image = Image.fromarray(frame)
        if max_width is not None and image.width > max_width:
            height = max(1, round(image.height * max_width / image.width))
            image = image.resize((max_width, height), Image.Resampling.LANCZOS)
        small.append(image)

    picks = sorted({round(k * (len(small) - 1) / 15) for k in range(16)}) if len(small) > 1 else [0]
    w, h = small[0].size
    mosaic = Image.new("RGB", (w, h * len(picks)))
    for row, k in enumerate(picks):
        mosaic.paste(small[k], (0, row * h))
    palette = mosaic.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    indexed = [im.quantize(palette=palette, dither=Image.Dither.FLOYDSTEINBERG) for im in small]

    with atomic_output(path) as f:
        indexed[0].save(
            f, format="GIF", save_all=True, append_images=indexed[1:], duration=delay_ms, loop=loop, optimize=False
        )
    return Path(path)

