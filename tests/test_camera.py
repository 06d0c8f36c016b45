"""The [camera] table: named views, a fixed camera, keyframed paths through the steps."""

import numpy as np
import pytest
from PIL import Image

from cumuliform.render.camera import CameraParams

BOUNDS = ((0.0, 0.0, 0.0), (15_000.0, 6_000.0, 4_000.0))
"""A cloud field 15 km by 6 km, 4 km deep."""


def _path() -> CameraParams:
    return CameraParams(view="custom", key_steps=(100, 200, 300, 450),
                        key_positions_m=(0, -8000, 3000, 5000, -6000, 2500, 12000, -5000, 1500, 16000, 3000, 800),
                        key_targets_m=(7500, 3000, 1500) * 4, key_fovs_deg=(40, 45, 50, 35))


def test_a_path_passes_through_its_keyframes_smoothly_and_holds_at_its_ends():
    path = _path()
    positions = np.reshape(path.key_positions_m, (-1, 3))
    for step, position, fov in zip(path.key_steps, positions, path.key_fovs_deg):
        camera = path.camera(BOUNDS, 64, 36, step)
        np.testing.assert_allclose(camera.position, position, atol=1e-9)
        assert camera.fov_deg == pytest.approx(fov)
    np.testing.assert_allclose(path.camera(BOUNDS, 64, 36, 0).position, positions[0])
    np.testing.assert_allclose(path.camera(BOUNDS, 64, 36, 999).position, positions[-1])
    # a continuous velocity through each inner keyframe (a C1 curve: no kink)
    for step in path.key_steps[1:-1]:
        before = path.camera(BOUNDS, 64, 36, step).position - path.camera(BOUNDS, 64, 36, step - 0.01).position
        after = path.camera(BOUNDS, 64, 36, step + 0.01).position - path.camera(BOUNDS, 64, 36, step).position
        np.testing.assert_allclose(before, after, rtol=0.02, atol=1e-3)


def test_named_views_frame_the_field():
    ground = CameraParams(view="ground").camera(BOUNDS, 160, 90)
    assert ground.position[2] == pytest.approx(1.7) and ground.position[1] == 0.0
    forward = ground.basis()[0]
    assert forward[1] > 0.9 and 0.0 < forward[2] < 0.5  # across the field, a little above the horizon
    aerial = CameraParams(view="aerial").camera(BOUNDS, 160, 90)
    forward = aerial.basis()[0]
    assert forward[2] == pytest.approx(-np.sin(np.radians(30.0)))
    below = CameraParams(view="below").camera(BOUNDS, 160, 90)
    assert below.fov_deg <= 100.0 and below.basis()[0][2] == pytest.approx(1.0)


def test_a_fixed_camera_may_look_straight_down():
    camera = CameraParams(view="custom", position_m=(100.0, 200.0, 9000.0), target_m=(100.0, 200.0, 0.0))
    assert camera.camera(BOUNDS, 32, 32).basis()[0][2] == pytest.approx(-1.0)


def test_every_frame_of_a_run_uses_the_scene_camera_at_its_step(tmp_path, cached_default_primitive):
    import dataclasses
    from pathlib import Path

    from cumuliform.export.registry import choose_outputs
    from cumuliform.frames import FrameJob
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.scene import load_scene

    scene = load_scene(str(Path(__file__).parent / "scenes" / "tiny.toml"))
    path = CameraParams(view="custom", key_steps=(360, 420), key_positions_m=(600, -3000, 800, 1800, -2500, 1500),
                        key_targets_m=(600, 600, 900, 600, 600, 1200))
    scene = dataclasses.replace(scene, camera=path)
    sim = HybridSimulation.build(scene, primitive=cached_default_primitive)
    job = FrameJob.for_steps(sim, [360, 420], scene.render, tuple(choose_outputs([])), "test", scene.camera)
    for step in (360, 390, 420):
        expected = path.camera(job.grid, scene.render.width, scene.render.height, step)
        np.testing.assert_array_equal(job.camera(step).position, expected.position)
    job.write(360, ["png"], tmp_path)
    job.write(420, ["png"], tmp_path)
    first, last = (np.asarray(Image.open(tmp_path / f"frames/frame_{s:05d}.png"), float) for s in (360, 420))
    assert np.abs(first - last).mean() > 1.0  # another camera, another picture
