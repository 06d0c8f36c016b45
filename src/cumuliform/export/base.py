"""What an output is: a kind of file a run writes, with its options, its files per frame and its memory need.

Outputs are registered in ``cumuliform.export.registry``. An output writes one frame from a ``Frame``: the
step's ``CloudStep`` and, computed once for all the frame's outputs on first request, its density grid and
rendered image (``cumuliform.frames.FrameEvaluation`` is the implementation). An output may also write one file
for the whole run at its end (``finish``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from cumuliform.cloudstep import CloudStep
from cumuliform.grid import GridSpec

if TYPE_CHECKING:  # the renderer's types, for the outputs that describe the view (export/dcc.py)
    from cumuliform.render.camera import Camera
    from cumuliform.render.params import RenderParams
    from cumuliform.render.registry import Lights

__all__ = ["Frame", "FrameSizes", "Output", "OutputError", "OutputOption"]


class OutputError(ValueError):
    """An unknown output or a bad output option, in one line."""


class Frame(Protocol):
    """What an output gets to write one frame (see ``cumuliform.frames.FrameEvaluation``)."""

    cloud: CloudStep
    grid: GridSpec
    scene_name: str
    run_id: str
    """The run's fingerprint (with the step it names files' ids, the same in every rerun)."""
    threads: int
    camera: Camera
    """The frame's camera (the picture's)."""
    lights: Lights
    """The frame's sun, sky and ground."""
    render: RenderParams
    """The run's render settings (exposure, the cloud's optical constants)."""

    def density(self) -> np.ndarray:
        """(nz, ny, nx) float32 cloud-water mixing ratio (kg/kg), capped at the run's ceiling."""

    def mean(self, values: np.ndarray) -> np.ndarray:
        """Per voxel, the cloud-water-weighted mean of a per-particle quantity (0 where no cloud is)."""

    def hdr(self) -> np.ndarray:
        """(height, width, 3) float32 linear radiance of the frame's picture."""

    def rgb8(self) -> np.ndarray:
        """(height, width, 3) uint8 tone-mapped picture."""


@dataclass(frozen=True)
class FrameSizes:
    """What an output's memory grows with."""

    particles: int
    voxels: int
    pixels: int


@dataclass(frozen=True)
class OutputOption:
    """A setting of one output, offered on the command line as ``flag``."""

    name: str
    flag: str
    help: str
    default: Any
    parse: Callable[[str], Any] | None = None
    """Turns the flag's text into the value; None: a switch (present = True)."""


class Output:
    """One kind of file a run writes. Subclasses set the class attributes and ``write``; options are given at
    construction (``OUTPUT(name=value, ...)``, defaults from ``options``)."""

    name: ClassVar[str]
    help: ClassVar[str]
    options: ClassVar[tuple[OutputOption, ...]] = ()
    needs: ClassVar[tuple[str, ...]] = ()
    """Outputs whose files this one refers to: chosen with it, and finished before it."""
    bytes_per_particle: ClassVar[int] = 0
    """Memory a worker needs for this output beyond the frame's own (particle attributes, writer copies)."""
    bytes_per_voxel: ClassVar[int] = 0
    file_bytes_per_particle: ClassVar[int] = 0
    """Size of a frame's file, roughly (a cluster holds a frame's files in memory to send them)."""
    file_bytes_per_voxel: ClassVar[int] = 0
    file_bytes_per_pixel: ClassVar[int] = 0

    def __init__(self, **values: Any) -> None:
        known = {o.name: o for o in self.options}
        unknown = set(values) - set(known)
        if unknown:
            raise OutputError(f"{self.name} has no option {sorted(unknown)[0]!r} (options: "
                              f"{', '.join(known) or 'none'})")
        self.values = {name: values.get(name, option.default) for name, option in known.items()}
        self.check()

    def check(self) -> None:
        """Refuse option values that make no sense (OutputError, one line)."""

    def files(self, step: int) -> list[str]:
        """The files one frame writes, relative to the output folder."""
        raise NotImplementedError

    def write(self, frame: Frame, folder: Path) -> None:
        raise NotImplementedError

    def run_files(self) -> list[str]:
        """The files written once per run by ``finish``, relative to the output folder."""
        return []

    def finish(self, steps: Sequence[int], folder: Path, fps: int) -> None:
        """Write ``run_files`` once every frame's files are written."""

    def manifest_options(self) -> str:
        """The options that change this output's bytes, as the manifest records them."""
        return ";".join(f"{k}={_text(v)}" for k, v in self.values.items())

    def memory(self, sizes: FrameSizes) -> int:
        return self.bytes_per_particle * sizes.particles + self.bytes_per_voxel * sizes.voxels

    def file_bytes(self, sizes: FrameSizes) -> int:
        return (self.file_bytes_per_particle * sizes.particles + self.file_bytes_per_voxel * sizes.voxels
                + self.file_bytes_per_pixel * sizes.pixels)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self.values.items())})"

    def __eq__(self, other: object) -> bool:
        return type(other) is type(self) and other.values == self.values  # type: ignore[attr-defined]

    def __hash__(self) -> int:
        return hash((self.name, self.manifest_options()))


def _text(value: Any) -> str:
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value)
    return str(value)
