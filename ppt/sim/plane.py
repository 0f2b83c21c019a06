"""The parametric paper dart: named vertices, randomized designs, and their mass and panels.

Frame of a design: x to the right wing, y forward (the nose points to +y), z up; the origin is the
keel's trailing point. A design is only its vertices (a small pytree of numbers); everything a
simulator needs (mass, inertia, one ellipsoid per panel for the fluid model) is derived from them
on the CPU, once per design, by :func:`plane_geometry`.

Panels are triangles of folded paper, each drawn from three named vertices (``PANELS``). The two
extra point masses M and M' (a paper clip's halves, or the extra folds at the nose) stay on the
wing surface: their z follows from x and y, as in the paper's appendix A.3.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

VERTEX_NAMES: tuple[str, ...] = ("N", "K", "A", "A'", "B", "B'", "C", "C'", "M", "M'")
"""N nose, K keel's trailing point, A/A' wing roots at the trailing edge, B/B' wing tips, C/C'
winglet tips (behind the wing tips), M/M' the extra point masses (left, right)."""

PANELS: tuple[tuple[str, tuple[str, str, str]], ...] = (
    ("left_wing", ("N", "A", "B")),
    ("right_wing", ("N", "B'", "A'")),
    ("left_fin", ("N", "K", "A")),
    ("right_fin", ("N", "A'", "K")),
    ("left_winglet", ("A", "C", "B")),
    ("right_winglet", ("A'", "B'", "C'")),
)
MASS_POINTS: tuple[str, ...] = ("M", "M'")
SURFACE_VERTICES: tuple[str, ...] = VERTEX_NAMES[:8]
"""The vertices of the paper itself: the ones that can touch the ground."""

_BASE_VERTICES = {
    "N": (0.0, 0.27, 0.05),
    "K": (0.0, 0.0, 0.0),
    "A": (-0.012, 0.0, 0.046),
    "A'": (0.012, 0.0, 0.046),
    "B": (-0.095, 0.0, 0.05),
    "B'": (0.095, 0.0, 0.05),
    "C": (-0.095, -0.04, 0.062),
    "C'": (0.095, -0.04, 0.062),
    "M": (-0.02, 0.25, 0.0),
    "M'": (0.02, 0.25, 0.0),
}


def vertex_index(name: str) -> int:
    """Row of a named vertex in ``PlaneDesign.vertices``."""
    try:
        return VERTEX_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown vertex {name!r}; known: {', '.join(VERTEX_NAMES)}") from None


@struct.dataclass
class PlaneDesign:
    """One paper plane, or a batch of them with leading axes.

    vertices: (..., 10, 3) metres, rows in ``VERTEX_NAMES`` order. The z of M and M' is ignored and
    recomputed so that they lie on their wing (see :func:`project_mass_points`).
    """

    vertices: jax.Array

    def __getitem__(self, index) -> PlaneDesign:
        return PlaneDesign(vertices=self.vertices[index])

    def vertex(self, name: str) -> jax.Array:
        return self.vertices[..., vertex_index(name), :]


def project_mass_points(vertices):
    """Put M on the plane of the left wing and M' on the right wing's (z from x and y).

    vertices: (..., 10, 3). A NumPy array stays NumPy (``plane_geometry`` builds thousands of
    MuJoCo models one design at a time, where eager JAX operations, dispatched to an accelerator
    one by one, cost more than the model's compile); a JAX array or tracer stays JAX."""
    xp = jnp if isinstance(vertices, jax.Array) else np
    rows, cols = xp.arange(len(VERTEX_NAMES))[:, None], xp.arange(3)[None, :]
    out = vertices
    for point, wing in (("M", "left_wing"), ("M'", "right_wing")):
        a, b, c = (vertices[..., vertex_index(v), :] for v in dict(PANELS)[wing])
        normal = xp.cross(b - a, c - a)
        p = vertices[..., vertex_index(point), :]
        z = (
            a[..., 2]
            - (normal[..., 0] * (p[..., 0] - a[..., 0]) + normal[..., 1] * (p[..., 1] - a[..., 1])) / normal[..., 2]
        )
        out = xp.where((rows == vertex_index(point)) & (cols == 2), z[..., None, None], out)
    return out


def base_design() -> PlaneDesign:
    """The symmetric dart that every randomized design perturbs."""
    vertices = jnp.asarray(
        [_BASE_VERTICES[n] for n in VERTEX_NAMES], dtype=jnp.float64 if jax.config.x64_enabled else jnp.float32
    )
    return PlaneDesign(vertices=project_mass_points(vertices))


def _around_base(name: str, half_widths: tuple[float, float, float]) -> tuple[tuple[float, float], ...]:
    return tuple((b - h, b + h) for b, h in zip(_BASE_VERTICES[name], half_widths))


def _default_intervals() -> dict[str, tuple[tuple[float, float], ...]]:
    out = {}
    for side in ("", "'"):
        # z of B, B', C, C': DesignRanges.wing_tip_z and winglet_z (the report's ranges) replace these.
        out["B" + side] = _around_base("B" + side, (0.005, 0.005, 0.0))
        out["C" + side] = _around_base("C" + side, (0.005, 0.005, 0.0))
        out["M" + side] = _around_base("M" + side, (0.01, 0.02, 0.0))
    return out


RANGE_MODES = ("folded", "independent")
# The report's ranges of the two parameters it names (wing-tip z of B, B'; winglet z of C, C') and
# ppt's defaults, their part where folded designs reach the task's targets (docs/physics.md, from
# experiments/range_search.py): winglets 5 to 17 mm above the wing tips.
REPORT_WING_TIP_Z, REPORT_WINGLET_Z = (0.04, 0.06), (0.043, 0.063)
_PAIRS = (("A", "A'"), ("B", "B'"), ("C", "C'"), ("M", "M'"))


@dataclasses.dataclass(frozen=True)
class DesignRanges:
    """Per-vertex, per-axis intervals (metres) that randomized designs draw from, and how.

    ``mode="folded"`` (default): a sheet folded by hand is nearly symmetric. One uniform draw per
    left/right pair (A/A', B/B', C/C', M/M') and axis sets both vertices, mirrored in x; every free
    coordinate then moves by an independent uniform ``asymmetry`` (+-0.5 mm: two carefully made
    folds of one dart; at +-2 mm the range search finds the most lopsided designs rolling away from
    most targets), so a design may leave its interval by that much. ``mode="independent"``: the
    report's draw, every vertex coordinate uniform and independent; most of those designs roll over
    (docs/physics.md measures both).

    Intervals: vertices not named stay at the base design. Defaults: B/B' z in (0.045, 0.05) and
    C/C' z in (0.055, 0.062), the part of the report's (0.04, 0.06) and (0.043, 0.063) whose
    designs reach the targets (winglets below the wing tips dive, far above them stall short;
    ``REPORT_WING_TIP_Z``, ``REPORT_WINGLET_Z``) and are learned: in the paper's parameter-range
    search (130 designs of the report's ranges, an agent each, docs/studies.md) 63 of the 64 designs
    with winglets 0 to 14 mm above the wing tips were learned to within 0.3 m, 1 of 35 more than 2 mm
    below, and all 9 inside these defaults; B, C x and y within 5 mm of the base; M, M'
    within 1 cm (x) and 2 cm (y). The z of M and M' is not free (they stay on the wing).
    ``wing_tip_z`` and ``winglet_z``, the two parameters the report names, replace the z intervals
    of B, B' and C, C' (so they can be set from the command line); a collapsed interval gets no
    asymmetry.
    """

    intervals: Mapping[str, tuple[tuple[float, float], ...]] = dataclasses.field(default_factory=_default_intervals)
    wing_tip_z: tuple[float, float] = (0.045, 0.05)
    winglet_z: tuple[float, float] = (0.055, 0.062)
    mode: str = "folded"
    asymmetry: float = 0.0005

    def __post_init__(self):
        for name, box in self.intervals.items():
            vertex_index(name)
            if len(box) != 3 or any(len(iv) != 2 for iv in box):
                raise ValueError(f"vertex {name!r} needs 3 (low, high) intervals, got {box}")
            for axis, (lo, hi) in zip("xyz", box):
                if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                    raise ValueError(f"interval of {name}.{axis} must be finite with low <= high, got ({lo}, {hi})")
                if hi - lo > 0.06:
                    raise ValueError(f"interval of {name}.{axis} is wider than 6 cm and would fold the dart inside out")
        for name, (lo, hi) in (("wing_tip_z", self.wing_tip_z), ("winglet_z", self.winglet_z)):
            if not (np.isfinite(lo) and np.isfinite(hi) and 0.02 <= lo <= hi <= 0.08):
                raise ValueError(f"{name} must satisfy 0.02 <= low <= high <= 0.08 m, got ({lo}, {hi})")
        if self.mode not in RANGE_MODES:
            raise ValueError(f"mode must be one of {RANGE_MODES}, got {self.mode!r}")
        if not (np.isfinite(self.asymmetry) and 0 <= self.asymmetry <= 0.01):
            raise ValueError(f"asymmetry must be in [0, 0.01] m, got {self.asymmetry}")

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high), each (10, 3) in ``VERTEX_NAMES`` order; unnamed vertices collapse to the base."""
        base = np.asarray([_BASE_VERTICES[n] for n in VERTEX_NAMES], np.float64)
        lo, hi = base.copy(), base.copy()
        for name, box in self.intervals.items():
            i = vertex_index(name)
            lo[i], hi[i] = np.asarray(box, np.float64).T
        for names, (z_lo, z_hi) in ((("B", "B'"), self.wing_tip_z), (("C", "C'"), self.winglet_z)):
            for name in names:
                lo[vertex_index(name), 2], hi[vertex_index(name), 2] = z_lo, z_hi
        return lo, hi


def sample_designs(rng: jax.Array, count: int, ranges: DesignRanges = DesignRanges()) -> PlaneDesign:
    """Draw ``count`` designs as ``ranges.mode`` says (see :class:`DesignRanges`). Pure, jittable."""
    dtype = base_design().vertices.dtype
    lo, hi = (jnp.asarray(b, dtype) for b in ranges.bounds())
    u_rng, noise_rng = jax.random.split(rng)
    u = jax.random.uniform(u_rng, (count, *lo.shape), dtype)
    if ranges.mode == "independent":
        return PlaneDesign(vertices=project_mass_points(lo + u * (hi - lo)))
    for left, right in _PAIRS:  # the right vertex takes its left's draw, mirrored in x
        i, j = vertex_index(left), vertex_index(right)
        u = u.at[:, j].set(u[:, i] * jnp.asarray([-1.0, 1.0, 1.0], dtype) + jnp.asarray([1.0, 0.0, 0.0], dtype))
    a = ranges.asymmetry
    noise = jax.random.uniform(noise_rng, (count, *lo.shape), dtype, -a, a) * (hi > lo)  # free coordinates only
    return PlaneDesign(vertices=project_mass_points(lo + u * (hi - lo) + noise))


@dataclasses.dataclass(frozen=True)
class PaperSpec:
    """Physical constants of the paper and the fluid-model shape of its panels.

    An A4 sheet of 80 g/m^2 weighs 5 g. A folded dart carries half of it in the layers folded
    into the nose, so half the mass is spread over the panels and half sits at M and M'.
    """

    paper_mass: float = 0.0025  # kg spread over the panels by area
    extra_mass: float = 0.0025  # kg at M and M' (half each): the nose's folded layers, or a clip
    thickness: float = 0.001  # m: a panel's folded layers, the ellipsoids' third axis

    def __post_init__(self):
        if not (0 < self.paper_mass < 0.1):
            raise ValueError(f"paper_mass must be in (0, 0.1) kg, got {self.paper_mass}")
        if not (0 <= self.extra_mass < 0.1):
            raise ValueError(f"extra_mass must be in [0, 0.1) kg, got {self.extra_mass}")
        if not (0 < self.thickness < 0.01):
            raise ValueError(f"thickness must be in (0, 0.01) m, got {self.thickness}")


@dataclasses.dataclass(frozen=True)
class PlaneGeometry:
    """What one design means to a rigid-body simulator, in a frame at its centre of mass.

    Axes are the design's (x right, y forward, z up); only the origin moves to the COM, so a launch
    state's position is the plane's COM. Arrays are NumPy float64.
    """

    mass: float
    inertia: np.ndarray  # (3, 3) about the COM
    com: np.ndarray  # (3,) COM in design coordinates
    panel_pos: np.ndarray  # (6, 3) ellipsoid centres (panel centroids)
    panel_mat: np.ndarray  # (6, 3, 3) columns: in-plane major, in-plane minor, normal
    panel_semiaxes: np.ndarray  # (6, 3) ellipsoid semi-axes, last one half the thickness
    panel_area: np.ndarray  # (6,)
    surface_vertices: np.ndarray  # (8, 3) corners of the paper, for the ground test


def _triangle_second_moment(v: np.ndarray, mass: float) -> np.ndarray:
    """Integral of x x^T dm over a uniform triangle with corners v (3, 3), about the origin."""
    s = v.sum(axis=0)
    return mass / 12.0 * (v.T @ v + np.outer(s, s))


def plane_geometry(design: PlaneDesign, paper: PaperSpec = PaperSpec()) -> PlaneGeometry:
    """Mass, inertia and panel ellipsoids of one design (CPU, NumPy, float64)."""
    vertices = np.asarray(design.vertices, np.float64)
    if vertices.shape != (len(VERTEX_NAMES), 3):
        raise ValueError(f"plane_geometry takes one design, vertices (10, 3); got {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise ValueError("design has non-finite vertices")
    # NumPy float64 whatever JAX's mode: MuJoCo C's model must not depend on it. A wing seen
    # edge-on divides by zero here; its panel is refused as degenerate below.
    with np.errstate(divide="ignore", invalid="ignore"):
        vertices = project_mass_points(vertices)
    idx = {n: i for i, n in enumerate(VERTEX_NAMES)}
    tris = np.stack([vertices[[idx[c] for c in corners]] for _, corners in PANELS])  # (6, 3, 3)
    cross = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=-1)
    if np.any(area < 1e-5):
        raise ValueError(f"degenerate panel(s): {[PANELS[i][0] for i in np.flatnonzero(area < 1e-5)]}")
    panel_mass = paper.paper_mass * area / area.sum()
    points = vertices[[idx[n] for n in MASS_POINTS]]
    point_mass = np.full(len(MASS_POINTS), paper.extra_mass / len(MASS_POINTS))

    mass = panel_mass.sum() + point_mass.sum()
    centroid = tris.mean(axis=1)
    com = (panel_mass @ centroid + point_mass @ points) / mass
    second = sum(_triangle_second_moment(t - com, m) for t, m in zip(tris, panel_mass))
    second = second + sum(m * np.outer(p - com, p - com) for p, m in zip(points, point_mass))
    inertia = np.trace(second) * np.eye(3) - second

    # One ellipsoid per panel: same centroid and principal directions as the triangle, in-plane
    # semi-axes proportional to the triangle's radii of gyration, scaled to the triangle's area.
    mats, semiaxes = [], []
    for t, a in zip(tris, area):
        cov = _triangle_second_moment(t - t.mean(axis=0), 1.0)
        evals, evecs = np.linalg.eigh(cov)  # ascending; the smallest is the normal's (zero)
        major, minor = evecs[:, 2], evecs[:, 1]
        normal = np.cross(major, minor)
        ratio = np.sqrt(max(evals[2], 1e-18) / max(evals[1], 1e-18))
        b = np.sqrt(a / (np.pi * ratio))
        mats.append(np.stack([major, minor, normal], axis=1))
        semiaxes.append((ratio * b, b, paper.thickness / 2))
    return PlaneGeometry(
        mass=float(mass),
        inertia=inertia,
        com=com,
        panel_pos=centroid - com,
        panel_mat=np.stack(mats),
        panel_semiaxes=np.asarray(semiaxes),
        panel_area=area,
        surface_vertices=vertices[[idx[n] for n in SURFACE_VERTICES]] - com,
    )
