"""The design-to-model function in JAX against MuJoCo's compiler: every per-design leaf, the same
throws, and gradients that reach the design."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.sim.design_model import DESIGN_FIELDS, design_fleet, mat_to_quat, template_fleet
from ppt.sim.model import PhysicsConfig, build_fleet
from ppt.sim.plane import REPORT_WING_TIP_Z, REPORT_WINGLET_Z, DesignRanges, sample_designs
from ppt.sim.rotation import quat_to_mat
from ppt.sim.throw import FlightConfig, launch_from_action, throw

SHORT = FlightConfig(max_time=0.6, record_points=16)


def _relative(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.mark.parametrize("mode", ["folded", "independent"])
def test_every_design_leaf_equals_the_compiled_model_on_50_designs(mode):
    """float64: each leaf that differs between designs, and the fleet's own per-design arrays,
    within 1e-10 of MuJoCo's compiled model (relative to the leaf's largest entry); the body's
    principal axes up to a half turn about one of them (eigenvectors' signs), and the inertia
    tensor they make exactly."""
    with jax.enable_x64(True):
        wide = {"wing_tip_z": REPORT_WING_TIP_Z, "winglet_z": REPORT_WINGLET_Z} if mode == "independent" else {}
        ranges = DesignRanges(mode=mode, **wide)
        designs = sample_designs(jax.random.key(3), 50, ranges)
        ref = build_fleet(designs)
        mine = jax.jit(design_fleet)(designs.vertices, template_fleet())
        assert mine.model.body_mass.dtype == jnp.float64
        assert set(ref.batched_fields) == set(DESIGN_FIELDS) == set(mine.batched_fields)
        for field in DESIGN_FIELDS:
            if field == "body_iquat":
                continue
            assert _relative(getattr(mine.model, field), getattr(ref.model, field)) < 1e-10, field
        for field in ("geom_fluid", "surface_vertices", "vertices"):
            assert _relative(getattr(mine, field), getattr(ref, field)) < 1e-10, field
        # geom_fluid's added mass is ~1e-6 of its coefficients: check it on its own scale too.
        assert _relative(mine.geom_fluid[:, 1:7, 6:], ref.geom_fluid[:, 1:7, 6:]) < 1e-10
        rot_mine = jax.vmap(quat_to_mat)(mine.model.body_iquat[:, 1])
        rot_ref = jax.vmap(quat_to_mat)(ref.model.body_iquat[:, 1])
        overlap = np.abs(np.einsum("dki,dkj->dij", rot_mine, rot_ref))
        assert np.max(np.abs(overlap - np.eye(3))) < 1e-10
        tensor = lambda r, d: np.einsum("dij,dj,dkj->dik", r, d, r)  # noqa: E731
        inertia = ref.model.body_inertia[:, 1]
        assert _relative(tensor(rot_mine, mine.model.body_inertia[:, 1]), tensor(rot_ref, inertia)) < 1e-10


def test_jax_fleet_flies_the_throws_of_the_compiled_fleet():
    """float32, the default: the same launches flown on both fleets give the same trajectories."""
    designs = sample_designs(jax.random.key(4), 8)
    ref, mine = build_fleet(designs), jax.jit(design_fleet)(designs.vertices, template_fleet())
    actions = jnp.stack([jnp.linspace(-5.0, 20.0, 8), jnp.linspace(-20.0, 20.0, 8), jnp.linspace(4.0, 10.0, 8)], 1)
    launch = launch_from_action(actions, jnp.array([0.0, 0.0, 1.5]))
    fly = jax.jit(throw, static_argnums=3)
    a, b = fly(ref, launch, jnp.zeros(3), SHORT), fly(mine, launch, jnp.zeros(3), SHORT)
    assert np.all(np.asarray(a.mask) == np.asarray(b.mask))
    assert np.max(np.abs(np.asarray(a.trajectory) - np.asarray(b.trajectory))) < 1e-4
    # The designs differ, and so do their paths: the comparison is not between equal throws.
    assert np.ptp(np.asarray(a.trajectory[:, -1, 0])) > 0.01


def test_mat_to_quat_inverts_quat_to_mat_in_every_branch():
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(400, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    # Rotations near half turns about x, y and z reach the other three branches.
    quats[:3] = [[0.01, 1, 0.02, 0.03], [0.01, 0.02, 1, 0.03], [0.01, 0.02, 0.03, 1]]
    mats = jax.vmap(quat_to_mat)(jnp.asarray(quats))
    back = jax.vmap(quat_to_mat)(mat_to_quat(mats))
    assert np.max(np.abs(np.asarray(back - mats))) < 1e-5


def test_the_flight_is_differentiable_in_the_design():
    """Forward-mode derivative of a throw's last recorded position in one vertex coordinate
    (B's z, the wing tip) matches central differences: the gradient runs through the geometry,
    the principal axes and the fluid coefficients into the flight."""
    with jax.enable_x64(True):
        template = template_fleet(PhysicsConfig())
        vertices = sample_designs(jax.random.key(5), 1).vertices
        launch = launch_from_action(jnp.array([[8.0, 5.0, 7.0]]), jnp.array([0.0, 0.0, 1.5]))
        tangent = jnp.zeros_like(vertices).at[0, 4, 2].set(1.0)  # B.z

        def end(v):
            return throw(design_fleet(v, template), launch, jnp.zeros(3), SHORT).trajectory[0, -1, :3]

        value, derivative = jax.jit(lambda v: jax.jvp(end, (v,), (tangent,)))(vertices)
        h = 1e-6
        numeric = (jax.jit(end)(vertices + h * tangent) - jax.jit(end)(vertices - h * tangent)) / (2 * h)
        assert np.max(np.abs(np.asarray(derivative))) > 1.0  # metres per metre: the tip matters
        np.testing.assert_allclose(np.asarray(derivative), np.asarray(numeric), rtol=1e-4, atol=1e-6)


def test_design_fleet_refuses_a_single_design_without_a_batch_axis():
    with pytest.raises(ValueError, match="D, 10, 3"):
        design_fleet(sample_designs(jax.random.key(0), 1).vertices[0], template_fleet())
