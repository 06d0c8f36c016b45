"""The command line, end to end."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from cumuliform.cli import main
from cumuliform.primitive.fileformat import read_primitive


def test_primitive_command_writes_the_set_pictures_and_stats(tmp_path, empty_cache):
    out = tmp_path / "prim"
    assert main(["primitive", "--out", str(out), "--particles", "800", "--frames", "20", "--quiet"]) == 0
    primitive = read_primitive(out / "primitive.cfprim")
    assert primitive.n_particles == 800 and primitive.n_frames == 20
    stats = json.loads((out / "primitive_stats.json").read_text())
    assert stats["particles"] == 800 and stats["simulation"]["steps"] > 0
    strip = np.asarray(Image.open(out / "primitive_strip.png").convert("RGB"), np.float64)
    assert strip.shape[1] > 3 * strip.shape[0]  # a strip of frames side by side
    assert strip.std() > 10  # not a blank picture
    assert (out / "primitive_growth.png").stat().st_size > 10_000
    # a second run with the same parameters reuses the cached set
    assert main(["primitive", "--out", str(out), "--particles", "800", "--frames", "20", "--quiet"]) == 0
    assert json.loads((out / "primitive_stats.json").read_text())["built_now"] is False


def test_species_command_draws_every_species_from_its_cached_primitive(tmp_path, monkeypatch, default_primitive_set):
    import cumuliform.cli as cli
    from cumuliform.primitive.species import species_names, species_params

    asked = []

    def cached(params, progress=None):  # the real cache simulates each species on first use (minutes)
        asked.append(params)
        return default_primitive_set, tmp_path / "unused.cfprim", False

    monkeypatch.setattr(cli, "cached_primitive", cached)
    assert main(["species", "--out", str(tmp_path / "species.png"), "--quiet"]) == 0
    assert asked == [species_params(name) for name in species_names()]
    sheet = np.asarray(Image.open(tmp_path / "species.png").convert("RGB"), np.float64)
    assert sheet.shape[1] > 2 * sheet.shape[0] and sheet.std() > 10  # panels side by side, not blank


def test_bad_arguments_give_one_line_errors_and_status_2(tmp_path):
    for bad in (["--frames", "1"], ["--particles", "many"], ["--seed", "-3"]):
        run = subprocess.run([sys.executable, "-m", "cumuliform.cli", "primitive", "--out", str(tmp_path), *bad],
                             capture_output=True, text=True)
        assert run.returncode == 2
        assert run.stderr.strip().splitlines()[-1].startswith("cumuliform primitive: error: argument")
        assert "Traceback" not in run.stderr


def test_unwritable_output_is_a_clear_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    assert main(["primitive", "--out", str(blocker / "sub"), "--particles", "300", "--frames", "6",
                 "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(blocker) in err


def test_presets_command_lists_every_preset_and_prints_one(capsys):
    assert main(["presets"]) == 0
    listing = capsys.readouterr().out
    for name in ("fig1", "fig5", "fig6", "fig7a", "fig7b", "fig8", "fig9"):
        assert f"\n{name} " in listing
    assert "1,973,087" in listing
    assert main(["presets", "fig6"]) == 0
    assert "max_level = 5" in capsys.readouterr().out
    assert main(["presets", "fig66"]) == 2


def test_report_refuses_an_unknown_preset_before_running_any(tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["report", "--out", str(out), "--presets", "fig6,fig66", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'fig6,fig66'" in err and "fig7a" in err
    assert not (out / "runs").exists()


def test_simulate_command_writes_stats_and_pictures(tmp_path, cached_default_primitive):
    """On the tests' tiny scene (the presets' counts against Table 1 are test_hybrid.py's)."""
    out = tmp_path / "sim"
    tiny = Path(__file__).parent / "scenes" / "tiny.toml"
    assert main(["simulate", str(tiny), "--out", str(out), "--quiet"]) == 0
    stats = json.loads((out / "stats.json").read_text())
    for key in ("preset", "steps", "cloud_particles", "cloud_particles_per_level", "copies_per_level",
                "condensation_particles", "timings_s", "peak_rss_bytes"):
        assert key in stats
    assert stats["preset"] == "tiny" and stats["steps"] == 420
    assert stats["cloud_particles"] == sum(stats["cloud_particles_per_level"]) > 0
    assert len(stats["cloud_particles_per_level"]) == 3  # its max_level
    assert {"atmosphere", "genealogy", "cloud_particles_all_steps"} <= set(stats["timings_s"])
    for picture in ("density_map.png", "counts.png"):
        image = np.asarray(Image.open(out / picture).convert("L"), np.float64)
        assert image.std() > 5


def test_simulate_rejects_a_bad_scene_in_one_line_before_computing(tmp_path):
    scene = tmp_path / "bad.toml"
    scene.write_text("[mapping]\nselection_ratio = [1.5]\n")
    run = subprocess.run([sys.executable, "-m", "cumuliform.cli", "simulate", str(scene), "--out",
                          str(tmp_path / "out")], capture_output=True, text=True)
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml" in lines[0] and "selection_ratio" in lines[0] and "1.5" in lines[0]
    assert not (tmp_path / "out").exists()
