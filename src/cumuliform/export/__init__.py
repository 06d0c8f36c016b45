"""Pictures and videos of rendered animations: PNG, OpenEXR, contact sheets, MP4, GIF (all written atomically).

Images are ``(height, width, 3)`` RGB arrays: linear HDR floats for ``write_exr``, tone-mapped 8-bit sRGB
``uint8`` for everything else (or PNG paths where frames are streamed). See ``images`` and ``video``.
"""

from cumuliform.export.images import (
    atomic_path,
    contact_sheet,
    pick_contact_frames,
    read_exr,
    read_png,
    write_exr,
    write_png,
)
from cumuliform.export.video import write_gif, write_mp4

__all__ = [
    "atomic_path",
    "contact_sheet",
    "pick_contact_frames",
    "read_exr",
    "read_png",
    "write_exr",
    "write_gif",
    "write_mp4",
    "write_png",
]
