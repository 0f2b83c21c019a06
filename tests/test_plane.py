import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.plane import (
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


def test_default_ranges_are_the_reports():
    lo, hi = DesignRanges().bounds()
    for name in ("B", "B'"):
        assert (lo[vertex_index(name), 2], hi[vertex_index(name), 2]) == pytest.approx((0.04, 0.06))
    for name in ("C", "C'"):
        assert (lo[vertex_index(name), 2], hi[vertex_index(name), 2]) == pytest.approx((0.043, 0.063))
    base = np.array(base_design().vertices)
    base[[vertex_index("M"), vertex_index("M'")], 2] = 0.0  # not free: it follows from x and y
    assert np.all(lo <= base + 1e-7) and np.all(base <= hi + 1e-7)


def test_sampled_designs_are_asymmetric_within_ranges_and_reproducible():
    designs = sample_designs(jax.random.PRNGKey(0), 256)
    again = sample_designs(jax.random.PRNGKey(0), 256)
    np.testing.assert_array_equal(designs.vertices, again.vertices)
    v = np.asarray(designs.vertices)
    lo, hi = DesignRanges().bounds()
    free = np.ones_like(lo, bool)
    free[[vertex_index("M"), vertex_index("M'")], 2] = False  # z follows from x, y
    assert np.all((v >= lo - 1e-6) | ~free) and np.all((v <= hi + 1e-6) | ~free)
    left, right = v[:, vertex_index("C"), 2], v[:, vertex_index("C'"), 2]
    assert np.mean(np.abs(left - right)) > 0.003  # independent noise per side
    assert np.ptp(left) > 0.015  # spans most of (0.043, 0.063)


def test_mass_points_stay_on_their_wing():
    designs = sample_designs(jax.random.PRNGKey(1), 32)
    v = project_mass_points(designs.vertices)
    np.testing.assert_allclose(v, designs.vertices, atol=1e-7)
    n, a, b = (np.asarray(designs.vertex(k)) for k in ("N", "A", "B"))
    m = np.asarray(designs.vertex("M"))
    normal = np.cross(a - n, b - n)
    np.testing.assert_allclose(np.einsum("ij,ij->i", m - n, normal), 0, atol=1e-9)


def test_scale_zero_gives_the_base_design():
    designs = sample_designs(jax.random.PRNGKey(2), 4, DesignRanges(scale=0.0))
    lo, hi = DesignRanges().bounds()
    np.testing.assert_allclose(designs.vertices[0], project_mass_points(jnp.asarray((lo + hi) / 2)), atol=1e-7)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"intervals": {"Q": ((0, 1), (0, 1), (0, 1))}}, "unknown vertex"),
        ({"intervals": {"B": ((0.1, 0.0), (0, 0), (0, 0))}}, "low <= high"),
        ({"intervals": {"B": ((0, 0.2), (0, 0), (0, 0))}}, "inside out"),
        ({"scale": -1.0}, "scale"),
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
