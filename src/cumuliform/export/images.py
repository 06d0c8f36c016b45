"""Still pictures of rendered frames: 8-bit sRGB PNG, float OpenEXR, labelled contact sheets.

Inputs are the renderer's two kinds of image, both ``(height, width, 3)`` RGB arrays:

* **HDR**: linear-light float RGB (``float16``/``float32``/``float64``), what goes into an EXR;
* **8-bit**: tone-mapped sRGB ``uint8``, what goes into PNG, MP4, GIF and contact sheets. Tone mapping is not
  done here: a float array given where 8-bit is expected is an error, not silently converted.

Every writer is atomic: the file is written under a hidden temp name in the same directory
(``.NAME.<random>.tmp[.ext]``) and renamed over ``path`` only when complete, so a killed or failed run leaves
either the earlier file or the complete new one, never a torn file and no temp file (``cumuliform.atomic``).
Parent directories are created. Writers return the ``Path`` written.

Wrong arguments raise ``ValueError`` naming the argument (``rgb8``, ``hdr``, ``images[2]``, ...).
"""

from __future__ import annotations

import bisect
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Literal, Union

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from cumuliform.atomic import atomic_output, atomic_path
from cumuliform.export.base import Frame, Output
from cumuliform.validation import as_int

__all__ = [
    "ImageSource",
    "atomic_path",
    "check_rgb8",
    "check_hdr",
    "load_rgb8",
    "write_png",
    "read_png",
    "write_exr",
    "read_exr",
    "pick_contact_frames",
    "contact_sheet",
    "ExrOutput",
    "PngOutput",
]

#: An 8-bit frame: a ``(h, w, 3)`` uint8 array, or the path of an image file (PNG) holding one.
ImageSource = Union[str, os.PathLike, np.ndarray]

_HALF_MAX = float(np.finfo(np.float16).max)  # 65504


# ---------------------------------------------------------------------------------------------------------------
# ---------------------------------------------------------------------------------------------------------------
# argument checks


def _describe(value: object) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} and dtype {value.dtype}"
    return f"a {type(value).__name__}"


def _check_shape(name: str, image: object) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name} must be a numpy array of shape (height, width, 3), got {_describe(image)}")
    if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"{name} must have shape (height, width, 3) with height, width >= 1, got shape {image.shape}")
    return image


def check_rgb8(name: str, image: object) -> np.ndarray:
    """``image`` as a C-contiguous ``(h, w, 3)`` uint8 array (tone-mapped sRGB), else ValueError naming ``name``."""
    image = _check_shape(name, image)
    if image.dtype != np.uint8:
        hint = "; tone-map HDR images to 8-bit sRGB first" if image.dtype.kind == "f" else ""
        raise ValueError(f"{name} must have dtype uint8 (8-bit sRGB), got {image.dtype}{hint}")
    return np.ascontiguousarray(image)


def check_hdr(name: str, image: object) -> np.ndarray:
    """``image`` as a ``(h, w, 3)`` float array of finite values (linear HDR), else ValueError naming ``name``.

    float16 and float32 arrays are returned as they are (contiguous), float64 is converted to float32.
    """
    image = _check_shape(name, image)
    if image.dtype not in (np.float16, np.float32, np.float64):
        raise ValueError(f"{name} must have a float dtype (float16, float32 or float64; linear HDR), got {image.dtype}")
    if not np.isfinite(image).all():
        raise ValueError(f"{name} must hold finite values only (no NaN or infinity)")
    if image.dtype == np.float64:
        image = image.astype(np.float32)
    return np.ascontiguousarray(image)


def load_rgb8(name: str, source: ImageSource) -> np.ndarray:
    """An 8-bit RGB frame from a ``(h, w, 3)`` uint8 array or an image file's path, checked like ``check_rgb8``.

    Files are converted to RGB (grey and palette images expanded; an alpha channel is dropped, not composited).
    """
    if isinstance(source, (str, os.PathLike)):
        try:
            with Image.open(source) as im:
                return np.asarray(im.convert("RGB"))
        except (OSError, Image.DecompressionBombError) as err:
            raise ValueError(f"{name} = {os.fspath(source)!r} could not be read as an image: {err}") from err
    return check_rgb8(name, source)


# ---------------------------------------------------------------------------------------------------------------
# PNG and EXR


def write_png(path: str | os.PathLike[str], rgb8: np.ndarray) -> Path:
    """Write a ``(h, w, 3)`` uint8 sRGB image as an 8-bit RGB PNG (Pillow), atomically; returns the path."""
    rgb8 = check_rgb8("rgb8", rgb8)
    image = Image.fromarray(rgb8)
    with atomic_output(path) as f:
        image.save(f, format="PNG", compress_level=6)
    return Path(path)


def read_png(path: str | os.PathLike[str]) -> np.ndarray:
    """A PNG (or any image Pillow reads) as a ``(h, w, 3)`` uint8 RGB array."""
    return load_rgb8("path", path)


def write_exr(
    path: str | os.PathLike[str], hdr: np.ndarray, pixel_type: Literal["float", "half"] = "float"
) -> Path:
    """Write a linear HDR ``(h, w, 3)`` float image as an RGB OpenEXR file, atomically; returns the path.

    Channels ``R``, ``G``, ``B``, scanline, ZIP compression (lossless). ``pixel_type``:

    * ``"float"`` (default): 32-bit float channels; a float32 image round-trips exactly (float16 is widened
      exactly, float64 rounded to float32);
    * ``"half"``: 16-bit half channels, half the size; relative error up to 2**-11 (about 0.05%), values
      beyond +-65504 (half's largest) are clipped to it, magnitudes below about 6e-8 flush to zero.

    Values must be finite. Uses the ``OpenEXR`` package (``openexr`` on PyPI, >= 3.3: ``OpenEXR.File``).
    """
    import OpenEXR

    hdr = check_hdr("hdr", hdr)
    if pixel_type == "float":
        pixels = hdr.astype(np.float32, copy=False)
    elif pixel_type == "half":
        pixels = np.clip(hdr, -_HALF_MAX, _HALF_MAX).astype(np.float16)
    else:
        raise ValueError(f"pixel_type must be 'float' or 'half', got {pixel_type!r}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_path(path, ".exr") as temp:
        with OpenEXR.File(header, {"RGB": np.ascontiguousarray(pixels)}) as exr:
            exr.write(os.fspath(temp))
    return Path(path)


def read_exr(path: str | os.PathLike[str]) -> np.ndarray:
    """An OpenEXR file's ``R``, ``G``, ``B`` channels as a ``(h, w, 3)`` float32 array (half widened exactly).

    Other channels (alpha, depth, ...) are ignored; a file without all three of R, G, B is a ValueError.
    """
    import OpenEXR

    with OpenEXR.File(os.fspath(path), separate_channels=True) as exr:
        channels = exr.channels()
        missing = [c for c in "RGB" if c not in channels]
        if missing:
            raise ValueError(f"{os.fspath(path)!r} has no {', '.join(missing)} channel(s); found {sorted(channels)}")
        return np.stack([np.asarray(channels[c].pixels, dtype=np.float32) for c in "RGB"], axis=-1)


# ---------------------------------------------------------------------------------------------------------------
# contact sheets


def pick_contact_frames(
    steps_available: Iterable[int], count: int = 6, preferred: Iterable[int] | None = None
) -> list[int]:
    """The steps to show on a contact sheet, ascending, drawn from ``steps_available`` (rendered steps).

    * ``preferred`` given and not empty (a scene's ``paper.frames_shown``, e.g. Figure 5's 200, 380, 430, 500,
      550, 612): each preferred step mapped to the nearest available step (a tie goes to the earlier one);
      steps that map to the same frame are shown once, so fewer may come back; ``count`` is not used.
    * otherwise ``count`` steps evenly spaced over the available ones and ending at the last; the first
      available step is left out (an animation's first frame is mostly empty sky): with 613 steps 0..612 and
      ``count=6``: 102, 204, 306, 408, 510, 612. All of them when there are at most ``count``.
    """
    steps = sorted({as_int("steps_available[i]", s, low=0) for s in steps_available})
    if not steps:
        raise ValueError("steps_available must hold at least one step")
    wanted = [] if preferred is None else [as_int("preferred[i]", p, low=0) for p in preferred]
    if wanted:
        chosen = set()
        for p in wanted:
            i = bisect.bisect_left(steps, p)
            candidates = steps[max(i - 1, 0) : i + 1]
            chosen.add(min(candidates, key=lambda s: (abs(s - p), s)))
        return sorted(chosen)
    count = as_int("count", count, low=1)
    n = len(steps)
    if n <= count:
        return steps
    return [steps[math.floor((k + 1) * (n - 1) / count + 0.5)] for k in range(count)]


def _font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    """A legible sans-serif font of ``size`` pixels: Pillow's built-in scalable font (Pillow >= 10.1 with
    FreeType), else matplotlib's DejaVu Sans, else Pillow's small bitmap font as a last resort."""
    try:
        return ImageFont.load_default(size=size)
    except (TypeError, ImportError, OSError):  # Pillow < 10.1 (no size argument) or no FreeType
        pass
    try:
        from matplotlib import font_manager

        return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size)
    except (ImportError, OSError):
        return ImageFont.load_default()


def _label_text(label: object) -> str:
    if isinstance(label, str):
        return label
    try:
        return f"step {as_int('label', label)}"
    except ValueError:
        raise ValueError(f"labels must hold strings or int steps, got {label!r}") from None


def contact_sheet(
    images: Sequence[ImageSource],
    labels: Sequence[str | int] | None,
    path: str | os.PathLike[str],
    columns: int = 6,
    *,
    cell_width: int | None = None,
    font_size: int | None = None,
    background: tuple[int, int, int] = (255, 255, 255),
    text_color: tuple[int, int, int] = (0, 0, 0),
) -> Path:
    """Lay ``images`` out in a grid, each with its label centred below it, and save the sheet as a PNG; atomic.

    Like the paper's figures of frames (Figure 5: steps 200, 380, 430, 500, 550, 612 side by side).

    * ``images``: 8-bit frames, ``(h, w, 3)`` uint8 arrays or PNG paths, all the same size.
    * ``labels``: one per image; a string is drawn as is, an int ``n`` as ``"step n"``. ``None``: no labels and
      no label strip.
    * ``columns``: images per row (6: one row of six; 3: two rows of three); fewer when there are fewer images.
    * ``cell_width``: scale each image to this width (aspect kept, Lanczos); default: native size.
    * ``font_size``: label height in pixels; default 7% of the cell width, at least 12.

    Cells are separated by a gap of 1/50 of the cell width (at least 2 px) of ``background``.
    """
    images = list(images)
    if not images:
        raise ValueError("images must hold at least one image")
    texts = None
    if labels is not None:
        labels = list(labels)
        if len(labels) != len(images):
            raise ValueError(f"labels must hold one label per image: {len(images)} images, got {len(labels)} labels")
        texts = [_label_text(label) for label in labels]
    columns = as_int("columns", columns, low=1)
    if cell_width is not None:
        cell_width = as_int("cell_width", cell_width, low=1)
    if font_size is not None:
        font_size = as_int("font_size", font_size, low=1)

    frames = [load_rgb8(f"images[{i}]", im) for i, im in enumerate(images)]
    h0, w0 = frames[0].shape[:2]
    for i, frame in enumerate(frames):
        if frame.shape[:2] != (h0, w0):
            h, w = frame.shape[:2]
            raise ValueError(f"images[{i}] has size {w}x{h}, images[0] {w0}x{h0}: all must have the same size")
    tiles = [Image.fromarray(frame) for frame in frames]
    if cell_width is not None and cell_width != w0:
        cell_h = max(1, round(h0 * cell_width / w0))
        tiles = [tile.resize((cell_width, cell_h), Image.Resampling.LANCZOS) for tile in tiles]
    cw, ch = tiles[0].size

    gap = max(2, cw // 50)
    size = font_size or max(12, round(0.07 * cw))
    font = _font(size)
    strip = round(1.6 * size) if texts is not None else 0
    cols = min(columns, len(tiles))
    rows = math.ceil(len(tiles) / cols)
    sheet = Image.new("RGB", (cols * cw + (cols + 1) * gap, rows * (ch + strip) + (rows + 1) * gap), background)
    draw = ImageDraw.Draw(sheet)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        x = gap + c * (cw + gap)
        y = gap + r * (ch + strip + gap)
        sheet.paste(tile, (x, y))
        if texts is not None and texts[i]:
            # centred in the strip by its ink box (works for bitmap fonts too, unlike anchor="mm")
            left, top, right, bottom = draw.textbbox((0, 0), texts[i], font=font)
            tx = x + (cw - (right - left)) / 2 - left
            ty = y + ch + (strip - (bottom - top)) / 2 - top
            draw.text((round(tx), round(ty)), texts[i], fill=text_color, font=font)

    with atomic_output(path) as f:
        sheet.save(f, format="PNG", compress_level=6)
    return Path(path)


# ---------------------------------------------------------------------------------------------------------------
# as outputs of a run


class PngOutput(Output):
    """The frame's picture, tone-mapped: what the video, the GIF and the contact sheet are made of."""

    name = "png"
    help = "8-bit sRGB frames, frames/frame_NNNNN.png (always written)"
    file_bytes_per_pixel = 3

    @staticmethod
    def path(step: int) -> str:
        return f"frames/frame_{step:05d}.png"

    def files(self, step: int) -> list[str]:
        return [self.path(step)]

    def write(self, frame: Frame, folder: Path) -> None:
        write_png(folder / self.path(frame.cloud.step), frame.rgb8())


class ExrOutput(Output):
    """The frame's linear radiance, for grading and compositing."""

    name = "exr"
    help = "float OpenEXR frames of linear radiance, frames/frame_NNNNN.exr"
    file_bytes_per_pixel = 12

    def files(self, step: int) -> list[str]:
        return [f"frames/frame_{step:05d}.exr"]

    def write(self, frame: Frame, folder: Path) -> None:
        write_exr(folder / self.files(frame.cloud.step)[0], frame.hdr())
