import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.sim.plane import (
    REPORT_WING_TIP_Z,
    REPORT_WINGLET_Z,
    VERTEX_NAMES,
    DesignRanges,
    PaperSpec,
    base_design,
    plane_geometry,
    project_mass_points,
    sample_designs,
    vertex_index,
)


def test_base_design_is_symmetric_and_weighs_an_a4_sheet():
    base = base_design()
    v = np.asarray(base.vertices)
    for left, right in (("A", "A'"), ("B", "B'"), ("C", "C'"), ("M", "M'")):
        l, r = v[vertex_index(left)], v[vertex_index(right)]
        np.testing.assert_allclose(l * [-1, 1, 1], r, atol=1e-7)
    geo = plane_geometry(base)
    assert geo.mass == pytest.approx(0.005)
    assert abs(geo.com[0]) < 1e-9  # symmetric: COM on the centre line
    assert np.all(np.linalg.eigvalsh(geo.inertia) > 0)
    assert 0.012 < geo.panel_area.sum() < 0.04  # a dart's planform from one A4 sheet (0.0625 m^2 folded)


REPORT = DesignRanges(wing_tip_z=REPORT_WING_TIP_Z, winglet_z=REPORT_WINGLET_Z, asymmetry=0.002)


def test_default_ranges_lie_within_the_reports_with_winglets_above_the_wing_tips():
    lo, hi = DesignRanges().bounds()
    report_lo, report_hi = REPORT.bounds()
    assert np.all(lo >= report_lo - 1e-9) and np.all(hi <= report_hi + 1e-9)
    for name in ("B", "B'"):
        assert (report_lo[vertex_index(name), 2], report_hi[vertex_index(name), 2]) == pytest.approx((0.04, 0.06))
    for name in ("C", "C'"):
        assert (report_lo[vertex_index(name), 2], report_hi[vertex_index(name), 2]) == pytest.approx((0.043, 0.063))
    winglet_above_tip = lo[vertex_index("C"), 2] - hi[vertex_index("B"), 2]
    assert winglet_above_tip == pytest.approx(0.005)  # 5 mm at least (docs/physics.md)
    base = np.array(base_design().vertices)
    base[[vertex_index("M"), vertex_index("M'")], 2] = 0.0  # not free: it follows from x and y
    assert np.all(lo <= base + 1e-7) and np.all(base <= hi + 1e-7)


def _free_mask(lo, hi):
    return hi > lo  # the z of M, M' and unnamed vertices are not drawn


def test_independent_designs_are_the_reports_draw_within_ranges_and_reproducible():
    ranges = dataclasses.replace(REPORT, mode="independent")
    designs = sample_designs(jax.random.PRNGKey(0), 256, ranges)
    again = sample_designs(jax.random.PRNGKey(0), 256, ranges)
    np.testing.assert_array_equal(designs.vertices, again.vertices)
    v = np.asarray(designs.vertices)
    lo, hi = ranges.bounds()
    free = _free_mask(lo, hi)
    assert np.all((v >= lo - 1e-6) | ~free) and np.all((v <= hi + 1e-6) | ~free)
    left, right = v[:, vertex_index("C"), 2], v[:, vertex_index("C'"), 2]
    assert np.mean(np.abs(left - right)) > 0.003  # independent noise per side
    assert np.ptp(left) > 0.015  # spans most of (0.043, 0.063)


@pytest.mark.parametrize("ranges", [REPORT, DesignRanges()], ids=["report", "default"])
def test_folded_designs_are_symmetric_draws_plus_millimetres_of_asymmetry(ranges):
    assert ranges.mode == "folded" and DesignRanges().asymmetry == 0.0005
    v = np.asarray(sample_designs(jax.random.PRNGKey(0), 256, ranges).vertices)
    lo, hi = ranges.bounds()
    free = _free_mask(lo, hi)
    a = ranges.asymmetry
    assert np.all((v >= lo - a - 1e-6) | ~free) and np.all((v <= hi + a + 1e-6) | ~free)
    for left, right in (("B", "B'"), ("C", "C'"), ("M", "M'")):
        gap = np.abs(v[:, vertex_index(left)] * [-1, 1, 1] - v[:, vertex_index(right)])[:, :2]
        assert gap.max() <= 2 * a + 1e-6, (left, gap.max())  # mirror images within the asymmetry
        assert gap.mean() > a / 3  # but not exact ones
    left, span = v[:, vertex_index("C"), 2], np.subtract(*ranges.winglet_z[::-1])
    assert np.ptp(left) > 0.75 * span  # the symmetric part spans the winglet range
    exact = np.asarray(sample_designs(jax.random.PRNGKey(0), 8, DesignRanges(asymmetry=0.0)).vertices)
    np.testing.assert_allclose(exact[:, vertex_index("C")] * [-1, 1, 1], exact[:, vertex_index("C'")], atol=1e-7)


def test_mass_points_stay_on_their_wing():
    designs = sample_designs(jax.random.PRNGKey(1), 32)
    v = project_mass_points(designs.vertices)
    np.testing.assert_allclose(v, designs.vertices, atol=1e-7)
    n, a, b = (np.asarray(designs.vertex(k)) for k in ("N", "A", "B"))
    m = np.asarray(designs.vertex("M"))
    normal = np.cross(a - n, b - n)
    np.testing.assert_allclose(np.einsum("ij,ij->i", m - n, normal), 0, atol=1e-9)


def test_mass_points_are_projected_alike_in_numpy_and_in_jax_and_nothing_else_moves():
    # plane_geometry projects NumPy float64 designs one at a time, the samplers batched JAX ones
    raw = np.random.default_rng(0).uniform(-0.1, 0.1, (5, len(VERTEX_NAMES), 3)) + np.asarray(base_design().vertices)
    got = project_mass_points(raw)
    assert isinstance(got, np.ndarray) and got.dtype == np.float64
    with jax.enable_x64(True):
        want = np.asarray(project_mass_points(jnp.asarray(raw)))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
    moved = np.abs(got - raw) > 0
    assert moved[:, [vertex_index("M"), vertex_index("M'")], 2].all() and moved.sum() == 2 * len(raw)


def test_collapsed_intervals_draw_their_midpoint_design_without_asymmetry():
    lo, hi = DesignRanges().bounds()
    mid = (lo + hi) / 2

    def point(name, axis):
        return float(mid[vertex_index(name), axis]), float(mid[vertex_index(name), axis])

    collapsed = DesignRanges(
        intervals={n: tuple(point(n, axis) for axis in range(3)) for n in DesignRanges().intervals},
        wing_tip_z=point("B", 2), winglet_z=point("C", 2),
    )  # fmt: skip
    midpoint = np.asarray(project_mass_points(jnp.asarray(mid, jnp.float32)))
    for mode in ("folded", "independent"):
        designs = np.asarray(
            sample_designs(jax.random.PRNGKey(2), 4, dataclasses.replace(collapsed, mode=mode)).vertices
        )
        np.testing.assert_allclose(designs, np.broadcast_to(midpoint, designs.shape), atol=1e-7)  # no noise left
    base = np.asarray(base_design().vertices)
    # The midpoint is not the base design: the default winglet range is centred 3.5 mm lower.
    np.testing.assert_allclose(midpoint[vertex_index("C"), 2], 0.0585, atol=1e-7)
    assert base[vertex_index("C"), 2] - midpoint[vertex_index("C"), 2] == pytest.approx(0.0035, abs=1e-6)
    same = [n for n in ("N", "K", "A", "A'") if np.allclose(base[vertex_index(n)], midpoint[vertex_index(n)])]
    assert same == ["N", "K", "A", "A'"]  # vertices without intervals stay at the base


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"intervals": {"Q": ((0, 1), (0, 1), (0, 1))}}, "unknown vertex"),
        ({"intervals": {"B": ((0.1, 0.0), (0, 0), (0, 0))}}, "low <= high"),
        ({"intervals": {"B": ((0, 0.2), (0, 0), (0, 0))}}, "inside out"),
        ({"mode": "mirror"}, "mode"),
        ({"asymmetry": -0.001}, "asymmetry"),
    ],
)
def test_bad_ranges_are_rejected(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DesignRanges(**kwargs)


def test_bad_paper_and_degenerate_designs_are_rejected():
    with pytest.raises(ValueError, match="paper_mass"):
        PaperSpec(paper_mass=0.0)
    v = np.asarray(base_design().vertices).copy()
    v[vertex_index("B")] = v[vertex_index("A")]  # the left wing collapses to a line
    with pytest.raises(ValueError, match="degenerate"):
        plane_geometry(type(base_design())(vertices=jnp.asarray(v)))
    v[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        plane_geometry(type(base_design())(vertices=jnp.asarray(v)))
    assert len(VERTEX_NAMES) == 10
