"""The command-line face of cumuliform: the only module that prints to a terminal."""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

from tqdm import tqdm

from cumuliform import __version__
from cumuliform.atomic import atomic_output, save_json
from cumuliform.primitive.cache import cached_primitive
from cumuliform.primitive.preview import save_growth_plot, save_species_sheet, save_strip
from cumuliform.primitive.primitive_set import growth_curves
from cumuliform.primitive.species import describe_primitive, species, species_names, species_params
from cumuliform.scene import Scene, SceneError, list_presets, load_scene, preset_text


class CommandError(Exception):
    """A problem with the user's input: reported in one line, exit status 2."""


class _PhaseBars:
    """One progress bar per phase of a long job, created when the phase first reports: progress(phase, done, total)."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.bars: dict[str, tqdm] = {}

    def __enter__(self) -> "_PhaseBars":
        return self

    def __call__(self, phase: str, done: int, total: int) -> None:
        if self.quiet:
            return
        if phase not in self.bars:
            for finished in self.bars.values():  # phases run one after another: one live bar at a time
                finished.close()
            self.bars[phase] = tqdm(total=total, desc=phase, unit="frame" if phase == "primitive" else "step")
        bar = self.bars[phase]
        bar.update(done - bar.n)

    def __exit__(self, *exc: object) -> None:
        for bar in self.bars.values():
            bar.close()


def _primitive_command(args: argparse.Namespace) -> None:
    try:
        params = species_params(args.species, args.particles, args.frames, args.seed)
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
        "species": args.species,
        **describe_primitive(primitive),
    }
    save_json(stats, out / "primitive_stats.json")
    if not args.quiet:
        how = "built" if built else "taken from the cache"
        print(f"primitive set ({primitive.n_particles:,} particles, {primitive.n_frames} frames) {how}: {target}")
        print(f"pictures: {strip}, {growth}")


def _species_command(args: argparse.Namespace) -> None:
    """Every species' cached primitive (simulated on first use), what it looks like and its measured shape, and
    one picture of them all on one scale."""
    primitives = {}
    for name in species_names():
        with tqdm(total=1, unit="frame", desc=name, disable=args.quiet, leave=False) as bar:
            def progress(done: int, total: int, particles: int) -> None:
                bar.total = total
                bar.update(done - bar.n)

            primitives[name] = cached_primitive(species_params(name), progress)[0]
    sheet = save_species_sheet(primitives, Path(args.out))
    if args.quiet:
        return
    for name, primitive in primitives.items():
        shape = describe_primitive(primitive)["shape"]
        print(f"{name:13s} {shape['depth_m'] / 1e3:5.1f} km deep, {shape['max_width_m'] / 1e3:5.1f} km wide  "
              f"{species(name).looks}")
    print(f"picture: {sheet}")


def _presets_command(args: argparse.Namespace) -> None:
    if args.name:
        try:
            print(preset_text(args.name), end="")
        except SceneError as error:
            raise CommandError(str(error)) from None
        return
    print(f"{'preset':8} {'figure':>6} {'steps':>6} {'Table 1 particles':>18}  description")
    for scene in list_presets():
        count = f"{scene.paper.cloud_particles:,}" if scene.paper.cloud_particles else "-"
        figure = scene.figure if scene.figure is not None else "-"
        print(f"{scene.name:8} {figure:>6} {scene.steps:>6} {count:>18}  {scene.description}")
    print("\ncumuliform presets NAME prints a preset's scene file, a starting point for your own.")


def _blender_addon_command(args: argparse.Namespace) -> None:
    from cumuliform.blender import ADDON_FOLDER, write_addon_zip

    if args.path:
        print(ADDON_FOLDER)
        return
    python = args.python or sys.executable
    if not Path(python).exists():
        raise CommandError(f"--python {python!r} does not exist: give the Python that has cumuliform installed")
    try:
        out = write_addon_zip(args.out, python)
    except ValueError as error:
        raise CommandError(f"--out: {error}") from None
    print(f"wrote {out}: install it in Blender (Edit > Preferences > Add-ons > Install...); it runs cumuliform with "
          f"{python}")


def _simulate_command(args: argparse.Namespace) -> None:
    import resource

    from cumuliform.hybrid import HybridSimulation
    from cumuliform.noise import save_map_png
    from cumuliform.report import run_stats, save_counts_plot

    try:
        scene = load_scene(args.scene)
    except SceneError as error:
        raise CommandError(str(error)) from None
    out = Path(args.out)
    with _PhaseBars(args.quiet) as progress:
        sim = HybridSimulation.build(scene, progress=progress)
    started = time.perf_counter()
    buffers = sim.step_buffers()
    for t in tqdm(range(sim.steps + 1), desc="cloud particles", unit="step", disable=args.quiet):
        cloud = sim.step(t, buffers)
        if cloud.n_particles != sim.mapper.count(t):
            raise RuntimeError(f"step {t}: evaluated {cloud.n_particles} particles, genealogy says {sim.mapper.count(t)}")
    sim.timings_s["cloud_particles_all_steps"] = time.perf_counter() - started
    stats = run_stats(sim)
    stats["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    save_map_png(sim.density, _ensure_dir(out) / "density_map.png", title=f"{scene.name}: density map")
    save_counts_plot(sim, out / "counts.png")
    save_json(stats, out / "stats.json")
    if not args.quiet:
        paper = f" (paper, Table 1: {stats['paper_cloud_particles']:,})" if "paper_cloud_particles" in stats else ""
        print(f"{scene.name}: {stats['cloud_particles']:,} cloud particles at step {scene.steps}{paper}; "
              f"copies per level {stats['copies_per_level']}")
        print(f"wrote {out / 'stats.json'}, {out / 'density_map.png'}, {out / 'counts.png'}")


def _preview_command(args: argparse.Namespace) -> None:
    try:
        from cumuliform.preview.server import bind, create_app, serve
    except ImportError as error:
        raise CommandError(f"the preview needs a web server ({error.name} is missing): pip install starlette "
                           "uvicorn") from None
    from cumuliform.preview.session import PreviewSession, new_workdir

    with new_workdir() as workdir:
        with _PhaseBars(False) as progress:
            try:
                session = PreviewSession.open(args.scene, Path(workdir), preview_width=args.size, progress=progress)
            except SceneError as error:
                raise CommandError(str(error)) from None
            except ValueError as error:  # what the simulation refuses (MappingError)
                raise CommandError(f"{args.scene}: {error}") from None
        try:
            sock = bind(args.host, args.port)
        except OSError as error:
            raise CommandError(f"--host {args.host} --port {args.port}: cannot listen there "
                               f"({error.strerror or error})") from None
        session.frame(session.scene.steps)  # the kernels and the grid warm before the page asks
        host, port = sock.getsockname()[:2]
        print(f"cumuliform preview of {session.scene.name}: http://{host}:{port}/  (Ctrl-C stops it)", flush=True)
        serve(create_app(session, out_default=args.out, host=args.host), sock, open_browser=not args.no_browser)


_FLAG_OF_KEY = {"width": "--resolution", "height": "--resolution", "every_steps": "--every",
                "start_step": "--frames", "end_step": "--frames", "shading": "--shading",
                "renderer": "--renderer", "mitsuba_spp": "--spp"}
"""The [render] keys the command line sets, by the option that sets them (for its errors)."""


def _with_overrides(args: argparse.Namespace, scene: Scene) -> Scene:
    """The scene with this run's command-line options applied to its [render] table, checked as a whole (steps
    against [scene] steps, pixels, ...) like a scene file: a bad option is one line naming it, before anything runs."""
    import dataclasses

    from cumuliform.validation import ParameterError

    changes: dict[str, object] = {}
    if args.resolution:
        width, _, height = args.resolution.lower().partition("x")
        if not (width.isdigit() and height.isdigit()):
            raise CommandError(f"--resolution {args.resolution!r}: expected WIDTHxHEIGHT, e.g. 1280x720")
        changes.update(width=int(width), height=int(height))
    if args.every is not None:
        changes["every_steps"] = args.every
    if args.frames:
        start, sep, end = args.frames.partition(":")
        try:
            first = int(start) if start else -1
            last = int(end) if (sep and end) else (first if not sep else -1)
        except ValueError:
            raise CommandError(f"--frames {args.frames!r}: expected STEP, START:END, START: or :END") from None
        changes.update(start_step=first, end_step=last)
    if args.shading:
        changes["shading"] = args.shading
    if args.renderer:
        changes["renderer"] = args.renderer
    if args.spp is not None:
        changes["mitsuba_spp"] = args.spp
    if args.vapour is not None:
        changes["vapour"] = args.vapour
    try:
        camera = dataclasses.replace(scene.camera, view=args.view) if args.view else scene.camera
        return dataclasses.replace(scene, render=dataclasses.replace(scene.render, **changes), camera=camera)
    except ParameterError as error:
        if error.table == "camera" and args.view:
            raise CommandError(f"--view {args.view}: the scene's [camera] table expected {error.expected}") from None
        flag = _FLAG_OF_KEY.get(error.key) if error.key in changes else None
        where = f"{flag} (render {error.key} = {error.value!r})" if flag else f"[{error.table}] {error.key} = " \
            f"{error.value!r}"
        raise CommandError(f"{where}: expected {error.expected}") from None


def _run_command(args: argparse.Namespace) -> None:
    from cumuliform.cluster import ClusterError, ClusterOptions
    from cumuliform.export.base import OutputError
    from cumuliform.export.registry import choose_outputs, option_flags
    from cumuliform.outputs import OutputFolderError
    from cumuliform.run import MemoryBudgetError, RunOptions, run_scene

    try:
        scene = load_scene(args.scene)
    except SceneError as error:
        raise CommandError(str(error)) from None
    scene = _with_overrides(args, scene)
    params = scene.render
    names = [k.strip() for k in args.export.split(",") if k.strip()] if args.export else []
    if args.exr:
        names.append("exr")
    try:
        values = {option.name: getattr(args, option.name) for _, option in option_flags()
                  if getattr(args, option.name) is not None}
        outputs = tuple(choose_outputs(names, values))
    except OutputError as error:
        raise CommandError(str(error)) from None
    max_memory = _parse_bytes(args.max_memory) if args.max_memory else None
    if args.workers and args.scheduler:
        raise CommandError("--workers and --scheduler: choose one (local workers, or an existing Dask cluster)")
    if args.threads_per_worker and not (args.workers or args.scheduler):
        raise CommandError("--threads-per-worker needs --workers or --scheduler")
    cluster = (ClusterOptions(workers=args.workers, scheduler=args.scheduler,
                              threads_per_worker=args.threads_per_worker)
               if args.workers or args.scheduler else None)
    options = RunOptions(render=params, outputs=outputs, gif=not args.no_gif, overwrite=args.overwrite,
                         max_memory=max_memory, cluster=cluster)
    with _PhaseBars(args.quiet) as progress:
        try:
            outputs_made = run_scene(scene, args.out, options, progress=progress)
        except (MemoryBudgetError, OutputFolderError, ClusterError) as error:
            raise CommandError(str(error)) from None
    if not args.quiet:
        stats = outputs_made.stats
        r = stats["render"]
        print(f"{scene.name}: {stats['cloud_particles']:,} cloud particles at step {scene.steps}; "
              f"{r['frames']} frames ({r['rendered_now']} rendered now, {r['resumed']} kept from an earlier run)")
        print(f"wrote {outputs_made.video}, {outputs_made.contact_sheet}, {Path(args.out) / 'frames'}/, "
              f"{Path(args.out) / 'stats.json'}")


def _report_command(args: argparse.Namespace) -> None:
    from cumuliform.reproduction import build_report

    presets = [p.strip() for p in args.presets.split(",") if p.strip()] if args.presets else None
    width, _, height = args.resolution.lower().partition("x")
    if not (width.isdigit() and height.isdigit()):
        raise CommandError(f"--resolution {args.resolution!r}: expected WIDTHxHEIGHT, e.g. 480x270")
    with _PhaseBars(args.quiet) as progress:
        try:
            page = build_report(args.out, presets, int(width), int(height), progress=progress)
        except ValueError as error:
            raise CommandError(str(error)) from None
    if not args.quiet:
        print(f"wrote {page}")


def _parse_bytes(text: str) -> int:
    """'512M', '8G', '1.5GiB' or a plain number of bytes."""
    units = {"": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}
    cleaned = text.strip().upper().removesuffix("IB").removesuffix("B")
    number, unit = (cleaned[:-1], cleaned[-1]) if cleaned[-1:] in units and cleaned[-1:] != "" else (cleaned, "")
    try:
        value = float(number) * units[unit]
    except (ValueError, KeyError):
        raise CommandError(f"--max-memory {text!r}: expected a size such as 512M, 8G or 1.5GiB") from None
    if value <= 0:
        raise CommandError(f"--max-memory {text!r}: expected a positive size")
    return int(value)


def _ensure_dir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def _output_option(option):
    """An output option's argparse type: its own parser, with its one-line error."""
    from cumuliform.export.base import OutputError

    def parse(text: str):
        try:
            return option.parse(text)
        except OutputError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
    return parse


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


def _scene_command(commands, name: str, handler, help_text: str, description: str) -> argparse.ArgumentParser:
    """A subcommand that runs one scene: PRESET_OR_FILE, --out DIR (default out/NAME), --quiet."""
    command = commands.add_parser(name, help=help_text, description=description)
    command.add_argument("scene", metavar="PRESET_OR_FILE",
                         help="a preset name (see 'cumuliform presets') or a .toml file")
    command.add_argument("--out", default=f"out/{name}", help=f"output directory (default: out/{name})")
    command.add_argument("--quiet", action="store_true", help="no progress bars or summary")
    command.set_defaults(handler=handler)
    return command


def build_parser() -> argparse.ArgumentParser:
    from cumuliform.declare import keys_of
    from cumuliform.export.registry import ALWAYS, OUTPUTS, option_flags
    from cumuliform.render.camera import CameraParams

    parser = argparse.ArgumentParser(prog="cumuliform", description=__doc__)
    parser.add_argument("--version", action="version", version=f"cumuliform {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)
    primitive = commands.add_parser(
        "primitive", help="build the 3D cloud primitive set (physical fluid simulation) and save its pictures",
        description="Build the 3D cloud primitive set (paper Figure 2 by default: 16,401 particles, 154 frames), "
                    "cached in the user's cache directory, and write it with preview pictures to --out.")
    primitive.add_argument("--out", default="out/primitive", help="output directory (default: out/primitive)")
    primitive.add_argument("--species", choices=species_names(),
                           help="a cloud species simulated from its textbook sounding (default: paper Figure 2)")
    primitive.add_argument("--particles", type=_int_at_least(1), help="particles at the last frame (default 16401)")
    primitive.add_argument("--frames", type=_int_at_least(2), help="number of frames (default 154)")
    primitive.add_argument("--seed", type=_int_at_least(0), help="random seed (default 1)")
    primitive.add_argument("--rebuild", action="store_true", help="simulate again even if a cached set exists")
    primitive.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    primitive.set_defaults(handler=_primitive_command)

    species_parser = commands.add_parser(
        "species", help="the cloud species a scene can name: their shapes and one picture of them all",
        description="Show the cloud species ([mapping] species in a scene file): each one's depth, width and look, "
                    "and a picture of their primitives' last frames side by side on one scale (simulated and "
                    "cached on first use: a few minutes).")
    species_parser.add_argument("--out", default="species.png", help="the picture to write (default: species.png)")
    species_parser.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    species_parser.set_defaults(handler=_species_command)

    addon = commands.add_parser(
        "blender-addon", help="write the Blender add-on (a zip to install in Blender)",
        description="Write cumuliform's Blender add-on: a panel that runs a preset or scene file in the background "
                    "and imports the cloud as an animated OpenVDB volume with its material, sun and camera "
                    "(docs/openvdb.md).")
    addon.add_argument("--out", default="cumuliform_blender.zip", help="the zip to write "
                       "(default: cumuliform_blender.zip)")
    addon.add_argument("--python", help="the Python the add-on runs cumuliform with (default: this one)")
    addon.add_argument("--path", action="store_true", help="print the folder of the add-on installed with the "
                       "package instead")
    addon.set_defaults(handler=_blender_addon_command)

    presets = commands.add_parser("presets", help="list the built-in scenes (the paper's figures)",
                                  description="List the built-in scenes, or print one preset's scene file.")
    presets.add_argument("name", nargs="?", help="print this preset's scene file (TOML) instead")
    presets.set_defaults(handler=_presets_command)

    _scene_command(
        commands, "simulate", _simulate_command, "run the hybrid simulation of a scene without rendering",
        "Run the hybrid simulation (density map, rising vapour, recursive mapping) of a preset or a scene file, "
        "evaluate the cloud particles of every step, and write stats.json, density_map.png and counts.png to --out.")
    run = _scene_command(
        commands, "run", _run_command, "the main job: simulate a scene and render its animation",
        "Simulate a preset or scene file and render its animation: frames/*.png, animation.mp4, animation.gif, "
        "contact_sheet.png, stats.json (with render timings), density_map.png and counts.png in --out. A rerun "
        "of the same command keeps the frames already rendered (manifest.json lists them with checksums).")
    run.add_argument("--resolution", metavar="WxH", help="image size, e.g. 1280x720 (default: [render] width x height)")
    run.add_argument("--every", type=_int_at_least(1), metavar="N", help="render every N-th step")
    run.add_argument("--frames", metavar="START:END", help="steps to render: START:END, START:, :END or one STEP")
    run.add_argument("--view", choices=keys_of(CameraParams)["view"].choices, help="camera view (the [camera] table's)")
    run.add_argument("--shading", choices=("physical", "paper"), help="shading model")
    run.add_argument("--renderer", choices=("builtin", "mitsuba"),
                     help="builtin (fast, default) or mitsuba (path traced, multiple scattering: final quality)")
    run.add_argument("--vapour", action=argparse.BooleanOptionalAction, default=None,
                     help="draw the water-vapour and condensation particles, as the paper's Figure 5 (default: the "
                          "scene's [render] vapour)")
    run.add_argument("--spp", type=_int_at_least(1), help="samples per pixel of the mitsuba renderer (default 64)")
    run.add_argument("--exr", action="store_true", help="also write float OpenEXR frames (same as --export exr)")
    run.add_argument("--export", metavar="KINDS",
                     help="comma list of " + "; ".join(f"{name}: {cls.help}" for name, cls in OUTPUTS.items()
                                                       if name not in ALWAYS))
    for output, option in option_flags():
        if option.parse is None:
            run.add_argument(option.flag, dest=option.name, action="store_true", default=None,
                             help=f"{option.help} ({output} export)")
        else:
            run.add_argument(option.flag, dest=option.name, type=_output_option(option), metavar=option.name.upper(),
                             help=f"{option.help} ({output} export)")
    run.add_argument("--overwrite", action="store_true", help="redo frames and exports already on disk")
    run.add_argument("--no-gif", action="store_true", help="skip the animated GIF")
    run.add_argument("--max-memory", metavar="SIZE",
                     help="refuse, before rendering, a run whose processes (each worker, and this one) are estimated "
                          "to need more memory than this (e.g. 2G)")
    run.add_argument("--workers", type=_int_at_least(1), metavar="N",
                     help="compute frames on a local Dask cluster of N worker processes")
    run.add_argument("--scheduler", metavar="ADDRESS",
                     help="compute frames on an existing Dask cluster, e.g. tcp://10.0.0.5:8786 (docs/cluster.md)")
    run.add_argument("--threads-per-worker", type=_int_at_least(1), metavar="N",
                     help="Numba threads per Dask worker (default: the cores divided among local workers; on an "
                          "existing cluster, each worker's cores)")
    report = commands.add_parser(
        "report", help="the paper reproduced: every figure and Table 1 beside ours, in one HTML page",
        description="Run the presets at the steps the paper's figures show (cached primitives, resumable frames) "
                    "and write one self-contained HTML page: Table 1 with our counts and times, Figures 2, 3 and "
                    "5-9, and the checks that hold the physics.")
    report.add_argument("--out", default="out/report", help="output directory (default: out/report)")
    report.add_argument("--presets", metavar="NAMES", help="comma list of presets (default: all)")
    report.add_argument("--resolution", default="480x270", metavar="WxH", help="size of each frame (default 480x270)")
    report.add_argument("--quiet", action="store_true", help="no progress bars or summary")
    report.set_defaults(handler=_report_command)
    preview = commands.add_parser(
        "preview", help="tune a scene in the browser: sliders, a timeline and a painted map, live",
        description="Start a local web page that shows the scene's density map (paint on it, or load a picture), "
                    "its counts over the steps and the rendered frame of any step, with sliders for the keys that "
                    "shape it; each change rebuilds only what it invalidates. Save the scene as TOML, or render the "
                    "animation with 'cumuliform run', from the page (docs/preview.md).")
    preview.add_argument("scene", metavar="PRESET_OR_FILE", nargs="?", default="fig7a",
                         help="a preset name or a .toml file (default: fig7a)")
    preview.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1, this "
                                                             "machine only)")
    preview.add_argument("--port", type=_int_at_least(0), default=0, help="port (default: a free one, printed)")
    preview.add_argument("--no-browser", action="store_true", help="do not open the page in a browser")
    preview.add_argument("--size", type=_int_at_least(16), default=480, metavar="PIXELS",
                         help="longest side of the preview picture (default: 480)")
    preview.add_argument("--out", metavar="DIR", help="output folder the page offers for 'Render animation' "
                                                      "(default: out/NAME)")
    preview.set_defaults(handler=_preview_command)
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
