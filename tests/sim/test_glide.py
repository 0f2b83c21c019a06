"""The base dart as a glider: its polar against MuJoCo C's forces, its trim, and its steady glide."""

import sys
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "experiments"))
import glide_polar  # noqa: E402

from ppt.sim.model import PhysicsConfig, build_fleet, build_mj_model  # noqa: E402
from ppt.sim.plane import base_design  # noqa: E402

ALPHAS = np.array([-8.0, -2.0, 0.0, 3.0, 5.0, 8.0, 15.0, 25.0, 40.0])


def test_polar_is_mujoco_cs_fluid_force_decomposed_about_the_airflow():
    with jax.enable_x64(True):
        physics, design = PhysicsConfig(), base_design()
        ours = {k: np.asarray(v) for k, v in glide_polar.polar(build_fleet(design, physics), ALPHAS, 5.0).items()}
        qpos, qvel = (np.asarray(a) for a in glide_polar.attitude_states(ALPHAS, 5.0))
    m = build_mj_model(design, physics)
    d = mujoco.MjData(m)
    reference = np.zeros((len(ALPHAS), 6))
    for k in range(len(ALPHAS)):
        d.qpos[:], d.qvel[:] = qpos[k], qvel[k]
        mujoco.mj_forward(m, d)
        reference[k] = d.qfrc_fluid
    np.testing.assert_allclose(ours["qfrc"], reference, rtol=1e-9, atol=1e-12)
    # Airflow along -y: drag is the world force along -y, lift the force across it (+z), and the
    # pitching moment the body-frame torque about the wings' x axis.
    np.testing.assert_allclose(ours["drag"], -reference[:, 1], rtol=1e-9)
    np.testing.assert_allclose(ours["lift"], reference[:, 2], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ours["moment"], reference[:, 3], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(reference[:, [0, 4, 5]], 0.0, atol=1e-9)  # symmetric dart: no side force, roll, yaw
    assert np.all(ours["drag"] > 0)
    lift = ours["lift"]
    assert lift[0] < 0 < lift[4] < lift[6]  # lift grows with the angle of attack through zero


def test_trim_angle_is_where_the_pitching_moment_changes_sign_in_mujoco_c():
    fleet = build_fleet(base_design())
    alpha = np.linspace(-10.0, 50.0, 241)
    trim = glide_polar.trim_angle(alpha, np.asarray(glide_polar.polar(fleet, alpha, 5.0)["moment"]))
    assert 2.0 < trim < 10.0
    m = build_mj_model(base_design())
    d = mujoco.MjData(m)
    moments = []
    for a in (trim - 1.0, trim + 1.0):
        qpos, qvel = (np.asarray(x)[0] for x in glide_polar.attitude_states(np.array([a]), 5.0))
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(m, d)
        moments.append(d.qfrc_fluid[3])
    assert moments[0] > 0 > moments[1]  # nose up below trim, nose down above: a stable trim


def test_default_base_dart_glides_like_a_paper_dart():
    fleet = build_fleet(base_design())
    glide = glide_polar.steady_glide(fleet, glide_time=20.0, window=8.0)
    assert 4.0 <= glide["glide_ratio"] <= 6.0, glide
    assert 3.0 < glide["speed"] < 7.0, glide
    # The steady glide is the polar's trim: L/D there equals the flown glide ratio.
    alpha = np.linspace(-10.0, 50.0, 241)
    forces = {k: np.asarray(v) for k, v in glide_polar.polar(fleet, alpha, glide["speed"]).items()}
    trim = glide_polar.trim_angle(alpha, forces["moment"])
    assert np.interp(trim, alpha, forces["lift"] / forces["drag"]) == pytest.approx(glide["glide_ratio"], rel=0.05)
