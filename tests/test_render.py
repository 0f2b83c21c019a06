"""Videos of throws (ppt.render) on the CPU: a short clip's frames are not blank, change over time,
show the target and the plane where it flies; the pure pieces; the policy's filmed flights are the
evaluation's; and without a GL backend everything says so in one line."""

import ppt  # noqa: F401  (first: it sets MUJOCO_GL, which MuJoCo reads when it is imported)

# isort: split
import dataclasses
import functools
import os
import subprocess
import sys

import jax
import mujoco
import numpy as np
import pytest

from ppt import render
from ppt.config import override, preset
from ppt.host import build_fleets, run_keys
from ppt.learn import evaluation, learner
from ppt.sim.model import build_fleet, build_mj_model
from ppt.sim.plane import DesignRanges, PlaneDesign, sample_designs
from ppt.sim.throw import FlightConfig

CLIP = render.ClipConfig(width=160, height=120, fps=20.0, hold=0.25)
DESIGNS = sample_designs(jax.random.PRNGKey(0), 2, DesignRanges())
TARGET = np.array([0.4, 6.3, 1.0])


def _trajectory(points: int = 12, padding: int = 4) -> np.ndarray:
    """A made-up glide (T, 10) from (0, 0, 3) towards the target, pitching down, then masked padding."""
    s = np.linspace(0.0, 1.0, points)
    position = np.stack([0.5 * s**2, 6.0 * s, 3.0 - 2.4 * s**2], axis=-1)
    pitch = np.deg2rad(20.0 - 35.0 * s) / 2
    quat = np.stack([np.cos(pitch), np.sin(pitch), 0 * s, 0 * s], axis=-1)
    rows = np.concatenate([position, np.zeros((points, 3)), quat], axis=-1)
    return np.concatenate([rows, np.repeat(rows[-1:], padding, axis=0)])


def _shot(design: int = 1) -> render.Shot:
    trajectory = _trajectory()
    mask = np.arange(len(trajectory)) < 12
    return render.Shot(design, trajectory, mask, TARGET, interval=0.1, end_time=1.05, caption="test")


@pytest.fixture(scope="module")
def fleet():
    return build_fleet(DESIGNS)


@pytest.fixture(scope="module")
def frames(fleet):
    try:
        render.require_gl()
    except render.RenderError as err:
        pytest.skip(str(err))
    return render.film([_shot()], fleet, CLIP)


@pytest.fixture(scope="module")
def frames_without_plane(fleet, frames):
    """The same clip with the plane's geoms transparent: what differs from ``frames`` is the plane."""
    model = render.render_model(CLIP)
    plane = model.geom_bodyid == mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "plane")
    model.geom_rgba[plane, 3] = 0.0
    return render.film([_shot()], fleet, CLIP, model)


def _flying(frames) -> np.ndarray:
    return frames[: len(frames) - round(CLIP.hold * CLIP.fps)]


def _red(frame) -> np.ndarray:
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return (r > 150) & (g < 70) & (b < 70)


def _trail(frame) -> np.ndarray:
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return (r > 200) & (g > 140) & (b < 90)


def test_times_and_poses_pass_through_the_recorded_points():
    trajectory, mask = _trajectory(), np.arange(16) < 12
    times = render.point_times(mask, 0.1, 1.05)
    np.testing.assert_allclose(times, [*(0.1 * np.arange(11)), 1.05])  # the touchdown between record times
    qpos = render.interpolate_qpos(trajectory[mask], times, times)
    np.testing.assert_allclose(qpos, trajectory[mask][:, [0, 1, 2, 6, 7, 8, 9]], atol=1e-12)
    between = render.interpolate_qpos(trajectory[mask], times, np.array([0.05, 2.0]))
    np.testing.assert_allclose(between[0, :3], trajectory[:2, :3].mean(axis=0))
    np.testing.assert_allclose(between[1], qpos[-1])  # after the touchdown: the touchdown
    np.testing.assert_allclose(np.linalg.norm(between[:, 3:], axis=-1), 1.0)
    flipped = trajectory.copy()
    flipped[1, 6:10] *= -1  # the same orientation: the pose between must not swing through another
    np.testing.assert_allclose(render.interpolate_qpos(flipped[mask], times, np.array([0.05]))[0, 3:], between[0, 3:])


def test_the_camera_keeps_the_plane_and_the_target_in_the_picture():
    rng = np.random.default_rng(0)
    for _ in range(50):
        plane, target = rng.uniform([-5, -2, 0.1], [5, 12, 6]), rng.uniform([-5, 4, 0.5], [5, 10, 2.2])
        camera = render.chase_camera(plane, target, np.array([0.0, 0.0, 3.0]), CLIP)
        az, el = np.radians(camera.azimuth), np.radians(camera.elevation)
        forward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        eye = camera.lookat - camera.distance * forward
        right = np.cross(forward, [0.0, 0.0, 1.0]) / np.cos(el)
        for point, margin in ((plane, 0.5), (target, 0.8)):
            ray = point - eye
            depth = ray @ forward
            tan_y = np.tan(np.radians(render.FOVY / 2))
            assert depth > 0 and abs(ray @ right) / depth <= margin * tan_y * CLIP.width / CLIP.height + 1e-9
            assert abs(ray @ np.cross(right, forward)) / depth <= margin * tan_y + 1e-9


def test_a_fleet_design_is_drawn_with_its_own_geometry(fleet):
    model = render.render_model(CLIP)
    render.set_design(model, fleet, 1)
    own = build_mj_model(PlaneDesign(vertices=DESIGNS.vertices[1]))
    quat = np.array([0.9, 0.1, -0.3, 0.2])
    qpos = np.concatenate([[0.3, 2.0, 2.5], quat / np.linalg.norm(quat)])
    poses = []
    for m in (model, own):
        d = mujoco.MjData(m)
        d.qpos[:] = qpos
        mujoco.mj_kinematics(m, d)
        poses.append((d.geom_xpos.copy(), d.geom_xmat.copy(), m.geom_size.copy()))
    for a, b in zip(*poses):
        np.testing.assert_allclose(a[1:], b[1:], atol=1e-6)  # every geom but the ground


def test_frames_are_not_blank_and_change_over_time(frames):
    flying = _flying(frames)
    assert frames.shape == (len(frames), CLIP.height, CLIP.width, 3) and len(flying) == 22  # 1.05 s at 20 fps
    assert all(f.std() > 10 for f in frames), "a blank frame"
    assert all(np.any(a != b) for a, b in zip(flying[:-1], flying[1:])), "two flying frames are the same"
    assert np.abs(flying[0].astype(int) - flying[-1]).mean() > 10
    assert np.all(frames[len(flying) :] == flying[-1])  # the landing held


def test_the_target_and_the_path_flown_so_far_show(frames):
    flying = _flying(frames)
    assert 0 < _red(flying[0]).sum() < _red(flying[-1]).sum()  # closer as the plane arrives
    assert _trail(flying[0]).sum() == 0 < _trail(flying[len(flying) // 2]).sum()


def test_the_plane_is_drawn_in_every_frame_where_it_flies(frames, frames_without_plane):
    assert frames_without_plane.shape == frames.shape
    plane_pixels = np.any(frames != frames_without_plane, axis=-1)
    counts = plane_pixels.reshape(len(frames), -1).sum(axis=1)
    assert np.all(counts >= 5), counts
    # The camera keeps the plane near the middle of the picture, wherever the plane is.
    rows, cols = np.nonzero(plane_pixels[len(_flying(frames)) - 1])
    assert abs(rows.mean() - CLIP.height / 2) < CLIP.height / 4 and abs(cols.mean() - CLIP.width / 2) < CLIP.width / 4


def test_clips_are_written_as_gifs_and_refused_in_other_formats(frames, tmp_path):
    from PIL import Image

    path = render.write_clip(frames, tmp_path / "clip.gif", CLIP.fps)
    with Image.open(path) as gif:
        assert gif.n_frames >= len(_flying(frames)) and gif.size == (CLIP.width, CLIP.height)
    with pytest.raises(ValueError, match="a clip is a .gif or an .mp4"):
        render.write_clip(frames, tmp_path / "clip.avi", CLIP.fps)


@pytest.mark.smoke  # compiles a trainer of its own: make smoke runs it; make test films the end of a run (test_train)
def test_the_policys_filmed_throws_are_the_evaluations(tmp_path):
    config = override(preset("tiny", "multistep"), [])  # tests/learn/test_learner.py's programs: compiled once
    fleets = build_fleets(config)
    trainer = learner.make_train(config, fleets[0])
    state, rng = jax.jit(trainer.init)(jax.random.PRNGKey(0), trainer.data), run_keys(config).evaluation
    tasks = evaluation.evaluation_tasks(config, fleets[1].num_designs, rng)
    chosen = render.clip_episodes(fleets[1].num_designs, tasks.design.shape[0], planes=3, targets=2)
    assert chosen.tolist() == [0, 2, 1, 3]  # both unseen planes, two episodes each
    _, flights, _ = jax.jit(functools.partial(evaluation.evaluation_flights, config=config))(
        state, fleets[1], render.take_episodes(tasks, chosen)
    )  # the chosen episodes alone fly as they do within the whole evaluation
    rewards = np.asarray(jax.jit(trainer.evaluate)(state, fleets[1], rng))
    np.testing.assert_allclose(-np.asarray(flights.min_distance).T, rewards[chosen], rtol=1e-5, atol=1e-5)
    try:
        path = render.policy_clip(config, state, fleets[1], rng, tmp_path / "throws.gif", CLIP)
    except render.RenderError as err:
        pytest.skip(str(err))
    assert path.stat().st_size > 0


def test_without_a_gl_backend_rendering_fails_in_one_line_and_training_only_warns(tmp_path):
    script = (
        "import sys; from ppt import render, train;"
        f"render.clip_after_training(None, None, None, None, {str(tmp_path)!r});"
        f"sys.exit(render.main([{str(tmp_path)!r}]))"
    )
    env = {**os.environ, "MUJOCO_GL": "disable", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 2, proc.stderr
    assert lines[0].startswith("warning: no clip of the throws: MuJoCo has no OpenGL backend (MUJOCO_GL=disable)")
    assert lines[1].startswith("error: MuJoCo has no OpenGL backend") and "apt-get install libegl1" in lines[1]
    assert not (tmp_path / "figures").exists()


@pytest.mark.smoke  # a training run with the estimator's bank: half a minute (make smoke), to keep make test in CI's time
def test_a_bank_estimators_run_folder_loads_as_its_last_checkpoint(tmp_path):
    """``load_run`` rebuilds a run's state as a resume does, the estimator's bank of throws included
    (a bank run's trainer refuses to build without it)."""
    from ppt import train

    run = tmp_path / "run"
    bank = ["identity=estimate", "estimator.histories=8", "estimator.throws=6"]
    quiet = ["--no-progress", "--no-clip", "--no-best-launch"]
    assert train.main(["--preset", "tiny", *quiet, "episodes=4", "--run-dir", str(run), *bank]) == 0
    config, state, unseen = render.load_run(run)
    step, _ = train.checkpoints(run)[-1]
    assert config.estimates and int(state.step) == step > 0
    assert unseen.num_designs == config.evaluation.designs and state.estimator is not None


@pytest.fixture(scope="module")
def arm_shot():
    return render.arm_shot((20.0, 10.0, 2.9), build_fleet(DESIGNS[0]), 0, FlightConfig(), CLIP.fps)


def test_the_arms_shot_swings_to_the_release_and_the_plane_flies_from_its_hand(arm_shot):
    """The swing's last frame holds the plane where its flight starts, in the flight's first
    orientation; the swing moves the arm; a launch beyond the arm's speeds is refused in one line."""
    from ppt.sim import arm

    model = arm.build_arm_spec().compile()
    held = render.hold_in_hand(model, mujoco.MjData(model), arm_shot.arm_path[-1])
    first = arm_shot.trajectory[0]
    np.testing.assert_allclose(held[:3], first[:3], atol=1e-4)
    np.testing.assert_allclose(np.abs(held[3:] @ first[6:10]), 1.0, atol=1e-4)  # one orientation (q or -q)
    assert len(arm_shot.arm_path) >= 3 and np.abs(arm_shot.arm_path[-1] - arm_shot.arm_path[0]).max() > 0.1
    assert arm_shot.target is None and "2.90 m/s" in arm_shot.caption
    with pytest.raises(ValueError, match="cannot give the launch"):
        render.arm_shot((20.0, 10.0, 8.0), build_fleet(DESIGNS[0]), 0, FlightConfig(), CLIP.fps)


def test_the_arms_clip_shows_the_arm_swinging_then_the_flight(arm_shot, fleet, frames):
    """One frame per swing frame before the flight's; the arm's bodies are in the picture (the same
    frames without them differ), and they move during the swing."""
    with_arm = render.film([arm_shot], fleet, CLIP)
    without = render.film([dataclasses.replace(arm_shot, arm_path=None)], fleet, CLIP)
    swing = len(arm_shot.arm_path)
    assert len(with_arm) == len(without) + swing
    assert all(np.any(a != b) for a, b in zip(with_arm[swing:], without))  # the arm stands in every flight frame
    assert np.any(with_arm[0] != with_arm[swing - 1])


def test_render_takes_a_run_folder_or_an_arm_launch_not_both(tmp_path):
    for args in ([], [str(tmp_path), "--arm", "20", "10", "2.9"]):
        with pytest.raises(SystemExit):
            render.main(args)
