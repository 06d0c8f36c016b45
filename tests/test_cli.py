"""The command line, end to end."""

import json
import subprocess
import sys

import numpy as np
from PIL import Image

from cumuliform.cli import main
from cumuliform.primitive.fileformat import read_primitive


def test_primitive_command_writes_the_set_pictures_and_stats(tmp_path):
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
