"""Geodetic <-> local NED (apf_guidance.frames)."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance.frames import GeoOrigin, geodetic_to_ned, ned_to_geodetic, reframe_ned

HOME = GeoOrigin(47.397742, 8.545594, 488.0)


@pytest.mark.parametrize("origin", [HOME, GeoOrigin(0.0, 0.0, 0.0), GeoOrigin(-33.9, 151.2, 50.0),
                                    GeoOrigin(78.2, 15.6, 10.0), GeoOrigin(12.0, 179.999, 100.0)],
                         ids=["zurich", "null_island", "sydney", "svalbard", "antimeridian"])
def test_round_trip_below_a_millimetre(origin, rng):
    ned = rng.uniform([-5000, -5000, -300], [5000, 5000, 50], size=(200, 3))
    lat, lon, alt = ned_to_geodetic(ned, origin)
    back = geodetic_to_ned(lat, lon, alt, origin)
    assert back.shape == (200, 3)
    assert np.max(np.linalg.norm(back - ned, axis=1)) < 1e-3


def test_single_vector_and_origin():
    lat, lon, alt = ned_to_geodetic(np.zeros(3), HOME)
    assert lat == pytest.approx(HOME.lat_deg, abs=1e-12)
    assert lon == pytest.approx(HOME.lon_deg, abs=1e-12)
    assert alt == pytest.approx(HOME.alt_m, abs=1e-6)
    _, _, alt = ned_to_geodetic(np.array([0.0, 0.0, -10.0]), HOME)
    assert alt == pytest.approx(HOME.alt_m + 10.0, abs=1e-6), "NED: down -10 is 10 m up"
    ned = geodetic_to_ned(HOME.lat_deg, HOME.lon_deg, HOME.alt_m, HOME)
    assert ned.shape == (3,)
    np.testing.assert_allclose(ned, 0.0, atol=1e-6)


def test_one_degree_of_latitude_is_about_111_km():
    n, e, d = geodetic_to_ned(HOME.lat_deg + 1.0, HOME.lon_deg, HOME.alt_m, HOME)
    assert 110_900 < n < 111_500
    assert abs(e) < 1.0
    assert 900 < d < 1_050, "the point is below the tangent plane (Earth curvature, ~ n^2 / 2R)"
    n, e, _ = geodetic_to_ned(0.0, 1.0, 0.0, GeoOrigin(0.0, 0.0, 0.0))
    assert abs(n) < 1.0 and 111_000 < e < 111_400  # 1 deg of longitude at the equator: 111.32 km
    # Small offsets: 1e-5 deg of latitude ~ 1.11 m north.
    n, e, d = geodetic_to_ned(HOME.lat_deg + 1e-5, HOME.lon_deg, HOME.alt_m, HOME)
    assert n == pytest.approx(1.112, abs=0.005) and abs(e) < 1e-6 and abs(d) < 1e-4


def test_reframe_between_two_origins(rng):
    offset = np.array([300.0, -200.0, -5.0])          # B's origin in A's frame
    lat, lon, alt = ned_to_geodetic(offset, HOME)
    other = GeoOrigin(float(lat), float(lon), float(alt))
    np.testing.assert_allclose(reframe_ned(offset, HOME, other), 0.0, atol=1e-6)
    np.testing.assert_allclose(reframe_ned(np.zeros(3), other, HOME), offset, atol=1e-6)
    pts = rng.uniform([-500, -500, -50], [500, 500, 0], size=(50, 3))
    in_b = reframe_ned(pts, HOME, other)
    # Nearby frames: a translation up to sub-metre curvature and axis-tilt effects.
    assert np.max(np.abs(in_b - (pts - offset))) < 0.2
    np.testing.assert_allclose(reframe_ned(in_b, other, HOME), pts, atol=1e-3)
    # Same as going through geodetic explicitly.
    np.testing.assert_allclose(in_b, geodetic_to_ned(*ned_to_geodetic(pts, HOME), other), atol=1e-9)


def test_reframe_same_origin_is_identity():
    pts = np.array([[1.0, 2.0, -3.0], [4.0, -5.0, 6.0]])
    np.testing.assert_array_equal(reframe_ned(pts, HOME, GeoOrigin(*vars(HOME).values())), pts)


def test_ned_projector_agrees_with_pymap3d_over_a_task_area():
    from apf_guidance.frames import NedProjector

    rng = np.random.default_rng(3)
    for origin in (GeoOrigin(47.397742, 8.545594, 488.0), GeoOrigin(-33.9, 151.2, 20.0), GeoOrigin(70.0, -150.0, 0.0)):
        proj = NedProjector(origin)
        lat = origin.lat_deg + rng.uniform(-0.05, 0.05, 50)      # ~5 km
        lon = origin.lon_deg + rng.uniform(-0.05, 0.05, 50)
        alt = origin.alt_m + rng.uniform(-100, 3000, 50)
        want = geodetic_to_ned(lat, lon, alt, origin)
        got = np.array([proj(float(a), float(b), float(c)) for a, b, c in zip(lat, lon, alt, strict=True)])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
