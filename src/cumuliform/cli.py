"""The command-line face of cumuliform: the only module that prints to a terminal."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from tqdm import tqdm

from cumuliform import __version__
from cumuliform.atomic import atomic_output
from cumuliform.primitive.cache import cached_primitive
from cumuliform.primitive.params import PrimitiveParams
from cumuliform.primitive.preview import growth_curves, save_growth_plot, save_strip


class CommandError(Exception):
    """A problem with the user's input: reported in one line, exit status 2."""


def _primitive_command(args: argparse.Namespace) -> None:
    defaults = PrimitiveParams()
    try:
        params = PrimitiveParams(particles=args.particles or defaults.particles,
                                 frames=args.frames or defaults.frames,
                                 seed=defaults.seed if args.seed is None else args.seed)
    except ValueError as error:
        raise CommandError(str(error)) from None
    out = Path(args.out)
    started = time.perf_counter()
    with tqdm(total=params.frames, unit="frame", desc="primitive", disable=args.quiet) as bar:
        def progress(done: int, total: int, particles: int) -> None:
            bar.update(done - bar.n)
            bar.set_postfix(particles=f"{particles:,}", refresh=False)

        primitive, cached, built = cached_primitive(params, progress, rebuild=args.rebuild)
        bar.update(params.frames - bar.n)
    target = out / "primitive.cfprim"
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(target) as f, open(cached, "rb") as source:
        shutil.copyfileobj(source, f)
    strip = save_strip(primitive, out / "primitive_strip.png")
    growth = save_growth_plot(primitive, out / "primitive_growth.png")
    curves = growth_curves(primitive)
    stats = {
        "particles": primitive.n_particles,
        "frames": primitive.n_frames,
        "seed": params.seed,
        "built_now": built,
        "cache_file": str(cached),
        "wall_s": time.perf_counter() - started,
        "simulation": primitive.stats,
        "final_cloud_top_m": float(curves["cloud_top_m"][-1]),
        "final_cloud_base_m": float(curves["cloud_base_m"][-1]),
        "final_cloud_width_m": float(curves["cloud_width_m"][-1]),
    }
    with atomic_output(out / "primitive_stats.json") as f:
        f.write(json.dumps(stats, indent=2).encode())
    if not args.quiet:
        how = "built" if built else "taken from the cache"
        print(f"primitive set ({primitive.n_particles:,} particles, {primitive.n_frames} frames) {how}: {target}")
        print(f"pictures: {strip}, {growth}")


def _int_at_least(minimum: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {value}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cumuliform", description=__doc__)
    parser.add_argument("--version", action="version", version=f"cumuliform {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    primitive = commands.add_parser(
        "primitive", help="build the 3D cloud primitive set (physical fluid simulation) and save its pictures",
        description="Build the 3D cloud primitive set (paper Figure 2 by default: 16,401 particles, 154 frames), "
                    "cached in the user's cache directory, and write it with preview pictures to --out.")
    primitive.add_argument("--out", default="out/primitive", help="output directory (default: out/primitive)")
    primitive.add_argument("--particles", type=_int_at_least(1), help="particles at the last frame (default 16401)")
    primitive.add_argument("--frames", type=_int_at_least(2), help="number of frames (default 154)")
    primitive.add_argument("--seed", type=_int_at_least(0), help="random seed (default 1)")
    primitive.add_argument("--rebuild", action="store_true", help="simulate again even if a cached set exists")
    primitive.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    primitive.set_defaults(handler=_primitive_command)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.handler(args)
    except CommandError as error:
        print(f"cumuliform: error: {error}", file=sys.stderr)
        return 2
    except OSError as error:
        print(f"cumuliform: error: {error.filename or ''}: {error.strerror or error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
