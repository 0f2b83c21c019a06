"""Designs -> MuJoCo models (CPU, once per design) -> one batched ``mjx.Model`` (a ``Fleet``).

The plane is one rigid body with a free joint; its frame sits at the centre of mass with the
design's axes (x right, y forward, z up), so the free joint's linear velocity is the COM velocity.
Each paper panel is a thin ellipsoid geom that carries MuJoCo's ellipsoid fluid model
(``fluidshape="ellipsoid"``); the two extra masses are small massless spheres for show.

MJX's JAX backend ignores the ellipsoid model (it has only the inertia box), so ppt computes fluid
forces itself (``ppt.sim.fluid``). The batched ``mjx.Model`` in a ``Fleet`` is made from models without
air, so MJX's own fluid forces are compiled out, and then given the real air back in its ``opt``
leaves, which ppt's fluid reads; the fleet keeps MuJoCo's per-geom fluid coefficients beside it.
``build_mj_model`` (MuJoCo C) keeps the real air: it is the reference that ppt must match.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from ppt.sim.plane import PANELS, PaperSpec, PlaneDesign, plane_geometry

FLUID_MODELS = ("ellipsoid", "inertia_box")
INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "rk4": mujoco.mjtIntegrator.mjINT_RK4}


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Air, aerodynamic coefficients and integration: everything but the design itself.

    The fluid coefficients are MuJoCo's ``fluidcoef`` (blunt drag, slender drag, angular drag,
    Kutta lift, Magnus lift). MuJoCo's defaults (0.5, 0.25, 1.5, 1.0, 1.0) suit insects, not
    paper (see docs/physics.md): its blunt drag uses nearly the whole face area of a thin plate
    at any angle of attack, and its slender drag is a skin friction about fifty times paper's.
    Blunt drag 0.011 calibrates the base dart to a paper dart's steady glide ratio of 4.5
    (``experiments/glide_polar.py``).
    """

    fluid_model: str = "ellipsoid"
    blunt_drag: float = 0.011
    slender_drag: float = 0.01
    angular_drag: float = 1.5
    kutta_lift: float = 1.0
    magnus_lift: float = 1.0
    density: float = 1.204  # kg/m^3, air at 20 C
    viscosity: float = 1.81e-5  # Pa s, air at 20 C
    wind: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gravity: float = 9.81
    integrator: str = "rk4"
    timestep: float = 0.004
    paper: PaperSpec = PaperSpec()

    def __post_init__(self):
        if self.fluid_model not in FLUID_MODELS:
            raise ValueError(f"fluid_model must be one of {FLUID_MODELS}, got {self.fluid_model!r}")
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {tuple(INTEGRATORS)}, got {self.integrator!r}")
        for name in ("blunt_drag", "slender_drag", "angular_drag", "kutta_lift", "magnus_lift", "density", "viscosity"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not (0 < self.timestep <= 0.02):
            raise ValueError(f"timestep must be in (0, 0.02] s, got {self.timestep}")
        if len(self.wind) != 3 or not np.all(np.isfinite(self.wind)):
            raise ValueError(f"wind must be 3 finite numbers, got {self.wind}")
        if not (np.isfinite(self.gravity) and self.gravity >= 0):
            raise ValueError(f"gravity must be finite and >= 0, got {self.gravity}")

    @property
    def fluid_coefs(self) -> tuple[float, float, float, float, float]:
        return (self.blunt_drag, self.slender_drag, self.angular_drag, self.kutta_lift, self.magnus_lift)


def build_spec(design: PlaneDesign, physics: PhysicsConfig = PhysicsConfig()) -> mujoco.MjSpec:
    """The MJCF of one design as an ``MjSpec``; ``.compile()`` gives MuJoCo C's model."""
    geo = plane_geometry(design, physics.paper)
    spec = mujoco.MjSpec()
    spec.modelname = "paper_plane"
    opt = spec.option
    opt.timestep = physics.timestep
    opt.integrator = INTEGRATORS[physics.integrator]
    opt.density = physics.density
    opt.viscosity = physics.viscosity
    opt.wind = list(physics.wind)
    opt.gravity = [0.0, 0.0, -physics.gravity]
    opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT  # a flight ends at the ground test

    spec.worldbody.add_geom(
        name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[20, 20, 0.1], rgba=[0.3, 0.4, 0.5, 1]
    )
    body = spec.worldbody.add_body(name="plane", pos=[0, 0, 3])
    body.add_freejoint(name="flight")
    body.explicitinertial = True
    body.mass = geo.mass
    body.ipos = [0.0, 0.0, 0.0]
    i = geo.inertia
    body.fullinertia = [i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]

    ellipsoid = physics.fluid_model == "ellipsoid"
    for (name, _), pos, mat, size in zip(PANELS, geo.panel_pos, geo.panel_mat, geo.panel_semiaxes):
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(mat).reshape(-1))
        body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            size=list(size),
            pos=list(pos),
            quat=list(quat),
            contype=0,
            conaffinity=0,
            mass=0.0,
            fluid_ellipsoid=int(ellipsoid),
            fluid_coefs=list(physics.fluid_coefs),
            rgba=[0.9, 0.9, 0.95, 1] if "wing" in name else [0.5, 0.7, 0.5, 1],
        )
    com = geo.com
    for name, p in zip(("M", "M'"), (design.vertex("M"), design.vertex("M'"))):
        body.add_geom(
            name=name, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.004, 0, 0], pos=list(np.asarray(p, float) - com),
            contype=0, conaffinity=0, mass=0.0, rgba=[0.1, 0.1, 0.6, 1],
        )  # fmt: skip
    return spec


def build_mj_model(design: PlaneDesign, physics: PhysicsConfig = PhysicsConfig()) -> mujoco.MjModel:
    """MuJoCo C's model of one design, with the real air: the reference for ppt's physics."""
    return build_spec(design, physics).compile()


def _exact(values) -> str:
    """Numbers as MJCF writes them, each at full precision: ``repr`` of a float64 parses back to itself."""
    return " ".join(repr(float(v)) for v in np.atleast_1d(np.asarray(values, np.float64)))


# MJCF attribute -> MjSpec attribute of the numbers the flight reads, on bodies and geoms.
_EXACT_ATTRIBUTES = {"pos": "pos", "quat": "quat", "size": "size", "mass": "mass", "fluidcoef": "fluid_coefs"}


def to_mjcf(design: PlaneDesign, physics: PhysicsConfig = PhysicsConfig()) -> str:
    """MJCF XML of one design that plain MuJoCo loads (``mujoco.MjModel.from_xml_string``) into the
    model ``build_mj_model`` compiles, to the last bit.

    MuJoCo's writer (``MjSpec.to_xml``) keeps 6 significant digits and writes the body's inertia as
    compiled (principal moments and axes); a throw replayed from that XML lands millimetres away.
    Its XML is kept as the layout, and every number the flight reads is written again from the spec
    at full precision: the option's air, gravity and step, and each body's and geom's pose, size, mass
    and fluid coefficients, the inertia as the spec's ``fullinertia``.
    """
    import xml.etree.ElementTree as ET

    spec = build_spec(design, physics)
    spec.compile()
    root = ET.fromstring(spec.to_xml())
    option, opt = root.find("option"), spec.option
    for name in ("timestep", "density", "viscosity", "wind", "gravity"):
        option.set(name, _exact(getattr(opt, name)))
    for element in root.iter("body"):
        body = spec.body(element.get("name"))
        element.set("pos", _exact(body.pos))
        inertial = element.find("inertial")
        if inertial is not None:
            inertial.attrib = {
                "pos": _exact(body.ipos),
                "mass": _exact(body.mass),
                "fullinertia": _exact(body.fullinertia),
            }
    for element in root.iter("geom"):
        geom = spec.geom(element.get("name"))
        for attribute, field in _EXACT_ATTRIBUTES.items():
            if attribute in element.attrib:
                value = np.atleast_1d(getattr(geom, field))
                # the writer leaves out trailing values that are MuJoCo's defaults (a sphere's unused sizes)
                count = len(value) if attribute == "fluidcoef" else len(element.get(attribute).split())
                element.set(attribute, _exact(value[:count]))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


@struct.dataclass
class Fleet:
    """Many designs as one batched ``mjx.Model`` plus what MJX's JAX backend does not carry.

    Per-design leaves of ``model`` (those that differ between designs: mass, inertia, geom poses
    and sizes) have a leading axis of size ``num_designs``; the rest are shared, as in MuJoCo
    Playground's domain randomization. ``in_axes()`` gives the matching ``vmap`` axes. The air
    (``model.opt.density``, ``viscosity``, ``wind``) and the integrator live in ``model`` only.

    geom_fluid: (D, ngeom, 12) MuJoCo's compiled fluid coefficients (``mjModel.geom_fluid``);
      MJX stores them as static NumPy data, which cannot vary across a batch.
    surface_vertices: (D, 8, 3) corners of the paper in the body frame, for the ground test.
    vertices: (D, 10, 3) the designs' vertices (``PlaneDesign.vertices``), which the fleet was built from.
    timestep: the physics step, static because it sets loop lengths; every engine steps with it
      (``ppt.sim.dynamics``), and ``model.opt.timestep`` is not read.
    """

    model: mjx.Model
    geom_fluid: jax.Array
    surface_vertices: jax.Array
    vertices: jax.Array
    batched_fields: tuple[str, ...] = struct.field(pytree_node=False, default=())
    fluid_geoms: tuple[int, ...] = struct.field(pytree_node=False, default=())
    fluid_model: str = struct.field(pytree_node=False, default="ellipsoid")
    timestep: float = struct.field(pytree_node=False, default=0.004)

    @property
    def integrator(self) -> str:
        """The integrator's name in ``INTEGRATORS``, read from the model."""
        return {int(v): k for k, v in INTEGRATORS.items()}[int(self.model.opt.integrator)]

    @property
    def num_designs(self) -> int:
        return int(self.geom_fluid.shape[0])

    def in_axes(self) -> Fleet:
        """``vmap`` axes: 0 for per-design leaves, None for shared ones."""
        model_axes = jax.tree.map(lambda _: None, self.model).replace(**{f: 0 for f in self.batched_fields})
        return self.replace(model=model_axes, geom_fluid=0, surface_vertices=0, vertices=0)

    def take(self, index: jax.Array) -> Fleet:
        """The fleet of designs ``index`` (any integer shape flattened to one axis); jittable."""
        index = jnp.reshape(index, (-1,))
        axes = self.in_axes()
        return jax.tree.map(lambda x, a: x if a is None else x[index], self, axes, is_leaf=lambda x: x is None)


def _mjx_fields(model: mjx.Model) -> list[str]:
    return [f.name for f in dataclasses.fields(model) if isinstance(getattr(model, f.name), jax.Array)]


def build_fleet(designs: PlaneDesign | Sequence[PlaneDesign], physics: PhysicsConfig = PhysicsConfig()) -> Fleet:
    """Compile every design with MuJoCo (CPU) and batch them into one ``Fleet``."""
    if isinstance(designs, PlaneDesign):
        vertices = np.asarray(designs.vertices)
        vertices = vertices.reshape(-1, *vertices.shape[-2:])
    else:
        vertices = np.stack([np.asarray(d.vertices) for d in designs])
    if len(vertices) == 0:
        raise ValueError("build_fleet needs at least one design")
    dtype = jnp.float64 if jax.config.x64_enabled else jnp.float32
    mj_models = [build_mj_model(PlaneDesign(vertices=v), physics) for v in vertices]
    for m in mj_models:
        m.opt.density = 0.0  # ppt applies the fluid itself: MJX must not compile in its inertia box
        m.opt.viscosity = 0.0
        m.opt.wind[:] = 0.0
    template = mjx.put_model(mj_models[0], impl="jax")
    air = {"density": physics.density, "viscosity": physics.viscosity, "wind": np.asarray(physics.wind)}
    template = template.replace(
        opt=template.opt.replace(**{k: jnp.asarray(v, getattr(template.opt, k).dtype) for k, v in air.items()})
    )
    batched = {}
    for name in _mjx_fields(template):
        values = np.stack([np.asarray(getattr(m, name)) for m in mj_models])
        if np.asarray(getattr(template, name)).shape != values.shape[1:]:
            continue  # a field that put_model reshapes; it never depends on the design here
        if not np.all(values == values[:1]):
            batched[name] = jnp.asarray(values, getattr(template, name).dtype)
    surface = np.stack([plane_geometry(PlaneDesign(vertices=v), physics.paper).surface_vertices for v in vertices])
    return Fleet(
        model=template.replace(**batched),
        geom_fluid=jnp.asarray(np.stack([m.geom_fluid.reshape(m.ngeom, -1) for m in mj_models]), dtype),
        surface_vertices=jnp.asarray(surface, dtype),
        vertices=jnp.asarray(vertices, dtype),
        batched_fields=tuple(sorted(batched)),
        fluid_geoms=tuple(int(g) for g in np.flatnonzero(mj_models[0].geom_fluid.reshape(-1, 12)[:, 0] > 0)),
        fluid_model=physics.fluid_model,
        timestep=physics.timestep,
    )
