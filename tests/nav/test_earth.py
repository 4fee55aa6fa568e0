"""WGS-84 earth model against published values and identities."""
import numpy as np

from kns_service.nav import earth


def test_radii_of_curvature():
    r_n, r_e = earth.radii_m(0.0)
    assert np.isclose(r_e, earth.A_M)
    assert np.isclose(r_n, earth.A_M * (1 - earth.E2))
    r_n, r_e = earth.radii_m(np.pi / 2)
    assert np.isclose(r_n, r_e)                              # at the pole both are a^2 / b
    assert np.isclose(r_e, earth.A_M**2 / earth.B_M)


def test_normal_gravity_published_values():
    assert np.isclose(earth.gravity_mps2(0.0, 0.0), 9.7803253359, atol=1e-9)
    assert np.isclose(earth.gravity_mps2(np.pi / 2, 0.0), 9.8321849378, atol=1e-9)
    # free-air gradient near the surface is about -3.086e-6 s^-2
    lat = np.radians(45.0)
    grad = (earth.gravity_mps2(lat, 100.0) - earth.gravity_mps2(lat, 0.0)) / 100.0
    assert np.isclose(grad, -3.086e-6, rtol=3e-3)
    g = earth.gravity_n(np.array([0.1, 0.2]), np.array([0.0, 1000.0]))
    assert g.shape == (2, 3) and np.all(g[:, :2] == 0)


def test_earth_and_transport_rates():
    lat = np.radians(56.3)
    w = earth.omega_ie_n(lat)
    assert np.isclose(np.linalg.norm(w), earth.OMEGA_IE_RADPS)
    assert w[2] < 0                                          # Down component negative in the north
    v = np.array([[100.0, 0, 0], [0, 100.0, 0]])
    w_en = earth.omega_en_n(lat, 0.0, v)
    r_n, r_e = earth.radii_m(lat)
    assert np.allclose(w_en[0], [0, -100 / r_n, 0])
    assert np.allclose(w_en[1], [100 / r_e, 0, -100 * np.tan(lat) / r_e])


def test_ned_offset_matches_small_offset_error():
    lat0, lon0, h0 = np.radians(56.3), np.radians(44.0), 150.0
    r_n, r_e = earth.radii_m(lat0)
    lat = lat0 + 100.0 / (r_n + h0)
    lon = lon0 + 50.0 / ((r_e + h0) * np.cos(lat0))
    d = earth.ned_offset_m(lat, lon, h0 + 10.0, lat0, lon0, h0)
    assert np.allclose(d, [100.0, 50.0, -10.0], atol=0.01)
    e = earth.position_error_ned_m(lat, lon, h0 + 10.0, lat0, lon0, h0)
    assert np.allclose(e, [100.0, 50.0, -10.0], atol=1e-6)


def test_scalar_kernels_match_vectorized():
    lat = np.radians(np.linspace(-85, 85, 7))
    for la in lat:
        assert np.allclose(earth.radii_scalar_m(la), earth.radii_m(la), rtol=1e-15)
        assert np.isclose(earth.gravity_scalar_mps2(la, 1234.0), earth.gravity_mps2(la, 1234.0),
                          rtol=1e-15)
