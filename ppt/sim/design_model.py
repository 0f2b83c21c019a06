"""Designs -> what a flight reads, in JAX: a ``Fleet`` of many designs built on the device, differentiably.

``ppt.sim.model.build_fleet`` compiles every design with MuJoCo on the host, one at a time. The
flight (``ppt.sim.throw``, ``ppt.sim.dynamics``, ``ppt.sim.fluid``) reads only a few of the
compiled numbers per design: the body's mass, its principal moments and axes, each panel
ellipsoid's pose and semi-axes with its added-mass coefficients (``geom_fluid``), and the paper's
corners. :func:`design_fleet` writes every per-design leaf that MuJoCo's compiler would (those,
and the few that only constraints or collisions read: ``body_subtreemass``, ``dof_M0``, the
invweights, ``geom_aabb``, ``geom_rbound``) as a pure JAX function of the vertices, into a
template fleet compiled once for any one design. So

- a fleet of thousands of fresh designs is built on the device, jitted, in milliseconds
  (``sample_designs`` then ``design_fleet``, both jittable), instead of on the host one design at
  a time; and
- the flight is differentiable in the design: gradients reach the vertices through the geometry
  (``ppt.identify`` fits designs to recorded throws that way).

Every step follows its host counterpart: ``ppt.sim.plane.plane_geometry`` (mass, inertia, panel
ellipsoids), ``build_spec`` (geom poses) and MuJoCo's compiler (the body's principal axes, the
ellipsoid fluid model's added mass and inertia by 15-point Gauss-Kronrod quadrature as
``mjCGeom::GetAddedMassKappa``, ``SetFluidCoefs``); tests/sim/test_design_model.py checks each
leaf against the MuJoCo-compiled fleet on random designs, and that both fly the same throws.
Eigenvectors are defined up to sign: a panel's or the body's axes may differ from MuJoCo's by a
half turn about one of them, which leaves every force the same (the ellipsoid and the inertia are
symmetric under it), and the test compares them so.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ppt.sim.model import Fleet, PhysicsConfig, build_fleet
from ppt.sim.plane import (
    MASS_POINTS,
    PANELS,
    SURFACE_VERTICES,
    VERTEX_NAMES,
    PaperSpec,
    PlaneDesign,
    base_design,
    project_mass_points,
)

DESIGN_FIELDS = (
    "body_inertia",
    "body_invweight0",
    "body_iquat",
    "body_mass",
    "body_subtreemass",
    "dof_M0",
    "dof_invweight0",
    "geom_aabb",
    "geom_pos",
    "geom_quat",
    "geom_rbound",
    "geom_size",
)
"""The ``mjx.Model`` leaves that differ between designs (``build_fleet``'s ``batched_fields``)."""

_IDX = {n: i for i, n in enumerate(VERTEX_NAMES)}
_PANEL_ROWS = np.asarray([[_IDX[c] for c in corners] for _, corners in PANELS], np.int32)  # (6, 3)
_MASS_ROWS = np.asarray([_IDX[n] for n in MASS_POINTS], np.int32)
_SURFACE_ROWS = np.asarray([_IDX[n] for n in SURFACE_VERTICES], np.int32)
_PANEL_GEOMS = np.arange(1, 1 + len(PANELS), dtype=np.int32)  # geom 0 is the ground, then one per panel, then M, M'
_MASS_GEOMS = np.arange(1 + len(PANELS), 1 + len(PANELS) + len(MASS_POINTS), dtype=np.int32)

# mjCGeom::GetAddedMassKappa: 15-point Gauss-Kronrod weights, nodes l = x^3 / (1 - x)^2 and dl/dx.
_KRONROD_W = np.array([
    0.01146766, 0.03154605, 0.05239501, 0.07032663, 0.08450236, 0.09517529, 0.10221647, 0.10474107,
    0.10221647, 0.09517529, 0.08450236, 0.07032663, 0.05239501, 0.03154605, 0.01146766,
])  # fmt: skip
_KRONROD_L = np.array([
    7.865151709349917e-08, 1.7347976913907274e-05, 0.0003548008144506193, 0.002846636252924549,
    0.014094260903596077, 0.053063261727396636, 0.17041978741317773, 0.5, 1.4036301548686991,
    3.9353484827022642, 11.644841677041734, 39.53187807410903, 177.5711362220801, 1429.4772912937397,
    54087.416549217705,
])  # fmt: skip
_KRONROD_D = np.array([
    5.538677720489877e-05, 0.002080868285293228, 0.016514126520723166, 0.07261900344370877,
    0.23985243401862602, 0.6868318249020725, 1.8551129519182894, 5.0, 14.060031152313941,
    43.28941239611009, 156.58546376397112, 747.9826085305024, 5827.4042950027115, 116754.0197944512,
    25482945.327264845,
])  # fmt: skip
_MJ_EPS = 1e-14  # MuJoCo's mjEPS


def _triangle_second_moment(v: jax.Array, mass: jax.Array) -> jax.Array:
    """Integral of x x^T dm over uniform triangles with corners v (..., 3, 3), about the origin."""
    s = jnp.sum(v, axis=-2)
    return mass[..., None, None] / 12.0 * (jnp.einsum("...ki,...kj->...ij", v, v) + s[..., :, None] * s[..., None, :])


def design_geometry(vertices: jax.Array, paper: PaperSpec = PaperSpec()) -> dict[str, jax.Array]:
    """``ppt.sim.plane.plane_geometry`` of one design (10, 3) in JAX (``vmap`` batches it): mass (),
    inertia (3, 3) and com (3,), the panels' ellipsoids panel_pos (6, 3), panel_mat (6, 3, 3),
    panel_semiaxes (6, 3), panel_area (6,), and surface_vertices (8, 3), in the dtype of ``vertices``.
    No check for degenerate panels (``plane_geometry`` refuses them): a traced design cannot raise."""
    vertices = project_mass_points(jnp.asarray(vertices))
    dtype = vertices.dtype
    tris = vertices[_PANEL_ROWS]  # (6, 3, 3)
    cross = jnp.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area = 0.5 * jnp.sqrt(jnp.sum(cross * cross, axis=-1))
    panel_mass = paper.paper_mass * area / jnp.sum(area)
    points = vertices[_MASS_ROWS]
    point_mass = jnp.full(len(MASS_POINTS), paper.extra_mass / len(MASS_POINTS), dtype)

    mass = jnp.sum(panel_mass) + jnp.sum(point_mass)
    centroid = jnp.mean(tris, axis=1)
    com = (panel_mass @ centroid + point_mass @ points) / mass
    second = jnp.sum(_triangle_second_moment(tris - com, panel_mass), axis=0)
    arm = points - com
    second = second + jnp.einsum("p,pi,pj->ij", point_mass, arm, arm)
    inertia = jnp.trace(second) * jnp.eye(3, dtype=dtype) - second

    cov = _triangle_second_moment(tris - centroid[:, None], jnp.ones(len(PANELS), dtype))
    evals, evecs = jnp.linalg.eigh(cov)  # ascending; the smallest is the normal's (zero)
    major, minor = evecs[..., :, 2], evecs[..., :, 1]
    normal = jnp.cross(major, minor)
    ratio = jnp.sqrt(jnp.maximum(evals[:, 2], 1e-18) / jnp.maximum(evals[:, 1], 1e-18))
    b = jnp.sqrt(area / (jnp.pi * ratio))
    semiaxes = jnp.stack([ratio * b, b, jnp.full_like(b, paper.thickness / 2)], axis=-1)
    return {
        "mass": mass,
        "inertia": inertia,
        "com": com,
        "panel_pos": centroid - com,
        "panel_mat": jnp.stack([major, minor, normal], axis=-1),
        "panel_semiaxes": semiaxes,
        "panel_area": area,
        "surface_vertices": vertices[_SURFACE_ROWS] - com,
    }


def mat_to_quat(mat: jax.Array) -> jax.Array:
    """MuJoCo's ``mju_mat2Quat`` of rotation matrices (..., 3, 3): the branch of the largest
    component, then normalized. Any of a rotation's two quaternions flies the same."""
    m = mat.reshape(*mat.shape[:-2], 9)
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = (m[..., i] for i in range(9))
    trace = m0 + m4 + m8

    def branch(big, a, b, c, order):
        s = 0.5 * jnp.sqrt(jnp.maximum(big, 1e-30))
        parts = {order[0]: s, order[1]: 0.25 * a / s, order[2]: 0.25 * b / s, order[3]: 0.25 * c / s}
        return jnp.stack([parts[i] for i in range(4)], axis=-1)

    q0 = branch(1 + trace, m7 - m5, m2 - m6, m3 - m1, (0, 1, 2, 3))
    q1 = branch(1 + m0 - m4 - m8, m7 - m5, m1 + m3, m2 + m6, (1, 0, 2, 3))
    q2 = branch(1 - m0 + m4 - m8, m2 - m6, m1 + m3, m5 + m7, (2, 0, 1, 3))
    q3 = branch(1 - m0 - m4 + m8, m3 - m1, m2 + m6, m5 + m7, (3, 0, 1, 2))
    cond = lambda c: c[..., None]  # noqa: E731
    q = jnp.where(cond(trace > 0), q0, jnp.where(cond((m0 > m4) & (m0 > m8)), q1, jnp.where(cond(m4 > m8), q2, q3)))
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def added_mass_kappa(dx: jax.Array, dy: jax.Array, dz: jax.Array) -> jax.Array:
    """MuJoCo's ``mjCGeom::GetAddedMassKappa`` (the same quadrature, so the same numbers)."""
    w, nodes, dl = (jnp.asarray(a, dx.dtype) for a in (_KRONROD_W, _KRONROD_L, _KRONROD_D))
    inv_x, inv_y, inv_z = (1.0 / (d * d) for d in (dx, dy, dz))
    scale = (dx**3 * dy * dz) ** 0.4
    lam = scale[..., None] * nodes
    ex, ey, ez = (1 + lam * inv[..., None] for inv in (inv_x, inv_y, inv_z))
    denom = ex * jnp.sqrt(ex * ey * ez)
    return jnp.sum(scale[..., None] * dl / denom * w, axis=-1) * inv_x


def fluid_added_inertia(size: jax.Array) -> jax.Array:
    """(..., 6) virtual mass (3) and virtual inertia (3) of ellipsoids with semi-axes (..., 3):
    MuJoCo's ``mjCGeom::SetFluidCoefs``, the last six numbers of a geom's ``geom_fluid``."""
    dx, dy, dz = size[..., 0], size[..., 1], size[..., 2]
    volume = 4.0 / 3.0 * jnp.pi * dx * dy * dz
    kx, ky, kz = added_mass_kappa(dx, dy, dz), added_mass_kappa(dy, dz, dx), added_mass_kappa(dz, dx, dy)

    def fac(a, b, ka, kb):  # (a^2 - b^2)^2 |kb - ka| / max(eps, |2 (a^2 - b^2) + (a^2 + b^2)(ka - kb)|)
        d = a * a - b * b
        return d * d * jnp.abs(kb - ka) / jnp.maximum(_MJ_EPS, jnp.abs(2 * d + (a * a + b * b) * (ka - kb)))

    virtual_mass = [volume * k / jnp.maximum(_MJ_EPS, 2 - k) for k in (kx, ky, kz)]
    virtual_inertia = [volume * f / 5 for f in (fac(dy, dz, ky, kz), fac(dz, dx, kz, kx), fac(dx, dy, kx, ky))]
    return jnp.stack(virtual_mass + virtual_inertia, axis=-1)


def principal_axes(inertia: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(principal moments (3,) in descending order, as MuJoCo's compiler orders them; the rotation
    (3, 3) whose columns are their axes, a proper one) of a symmetric inertia (3, 3)."""
    evals, evecs = jnp.linalg.eigh(inertia)
    evals, evecs = evals[::-1], evecs[:, ::-1]
    flip = jnp.where(jnp.linalg.det(evecs) < 0, -1.0, 1.0).astype(evecs.dtype)
    return evals, evecs.at[:, 2].multiply(flip)


def design_leaves(vertices: jax.Array, template: Fleet, paper: PaperSpec = PaperSpec()) -> dict[str, jax.Array]:
    """Every per-design leaf of a ``Fleet`` for one design (10, 3): the ``DESIGN_FIELDS`` of its
    ``mjx.Model`` and the fleet's own ``geom_fluid``, ``surface_vertices``, ``vertices``. The leaves
    shared by all designs (the ground, the spheres' sizes, the fluid coefficients of ``physics``)
    come from ``template``'s first design."""
    dtype = vertices.dtype
    geo = design_geometry(vertices, paper)
    m = template.model
    first = lambda name: getattr(m, name)[0] if name in template.batched_fields else getattr(m, name)  # noqa: E731
    moments, axes = principal_axes(geo["inertia"])
    mass = geo["mass"]
    body_mass = jnp.stack([jnp.zeros((), dtype), mass])
    body_inertia = jnp.stack([jnp.zeros(3, dtype), moments])
    body_iquat = jnp.stack([jnp.asarray([1.0, 0.0, 0.0, 0.0], dtype), mat_to_quat(axes)])
    rot_weight = jnp.trace(jnp.linalg.inv(geo["inertia"])) / 3  # the free joint's mean rotational inverse
    invweight = jnp.stack([1.0 / mass, rot_weight])
    # The spheres at M and M' sit at the design's own vertices, as build_spec places them.
    mass_pos = jnp.asarray(vertices)[_MASS_ROWS] - geo["com"]
    geom_pos = first("geom_pos").astype(dtype).at[_PANEL_GEOMS].set(geo["panel_pos"]).at[_MASS_GEOMS].set(mass_pos)
    geom_quat = first("geom_quat").astype(dtype).at[_PANEL_GEOMS].set(mat_to_quat(geo["panel_mat"]))
    size = geo["panel_semiaxes"]
    geom_size = first("geom_size").astype(dtype).at[_PANEL_GEOMS].set(size)
    geom_aabb = first("geom_aabb").astype(dtype).at[_PANEL_GEOMS, 3:].set(size)
    geom_rbound = first("geom_rbound").astype(dtype).at[_PANEL_GEOMS].set(jnp.max(size, axis=-1))
    geom_fluid = template.geom_fluid[0].astype(dtype).at[_PANEL_GEOMS, 6:].set(fluid_added_inertia(size))
    leaves = {
        "body_inertia": body_inertia,
        "body_invweight0": jnp.stack([jnp.zeros(2, dtype), invweight]),
        "body_iquat": body_iquat,
        "body_mass": body_mass,
        "body_subtreemass": jnp.stack([mass, mass]),
        "dof_M0": jnp.concatenate([jnp.full(3, mass), jnp.diagonal(geo["inertia"])]),
        "dof_invweight0": jnp.repeat(invweight, 3),
        "geom_aabb": geom_aabb,
        "geom_pos": geom_pos,
        "geom_quat": geom_quat,
        "geom_rbound": geom_rbound,
        "geom_size": geom_size,
    }
    leaves = {k: v.astype(getattr(m, k).dtype) for k, v in leaves.items()}
    return {**leaves, "geom_fluid": geom_fluid, "surface_vertices": geo["surface_vertices"], "vertices": vertices}


def template_fleet(physics: PhysicsConfig = PhysicsConfig()) -> Fleet:
    """A fleet of the base design compiled by MuJoCo (host, once): the shared structure, air and
    fluid coefficients that :func:`design_fleet` fills with any designs."""
    return build_fleet(base_design(), physics)


def design_fleet(vertices: jax.Array, template: Fleet, paper: PaperSpec = PaperSpec()) -> Fleet:
    """The ``Fleet`` of designs (D, 10, 3) (``PlaneDesign.vertices``), built in JAX from ``template``
    (``template_fleet`` of the same ``PhysicsConfig``; ``paper`` is that config's ``paper``): pure,
    jittable, differentiable in ``vertices``. It flies as ``build_fleet`` of the same designs does."""
    if isinstance(vertices, PlaneDesign):
        vertices = vertices.vertices
    vertices = jnp.asarray(vertices)
    if vertices.ndim != 3 or vertices.shape[1:] != (len(VERTEX_NAMES), 3):
        raise ValueError(f"design_fleet takes vertices (D, 10, 3), got {vertices.shape}")
    leaves = jax.vmap(lambda v: design_leaves(v, template, paper))(vertices)
    model_leaves = {k: leaves[k] for k in DESIGN_FIELDS}
    return template.replace(
        model=template.model.replace(**model_leaves),
        geom_fluid=leaves["geom_fluid"],
        surface_vertices=leaves["surface_vertices"],
        vertices=leaves["vertices"],
        batched_fields=DESIGN_FIELDS,
    )
