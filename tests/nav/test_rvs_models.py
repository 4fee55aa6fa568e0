"""RVS measurement models: Jacobians by finite differences, the noise model's 3-sigma
levels, and the terrain grid."""
import numpy as np
import pytest

from kns_service.aiding.radar_altitude import RadarAltitudeConfig, radar_altitude_measurement
from kns_service.aiding.rvs_velocity import DopplerConfig, doppler_measurement
from kns_service.aiding.terrain import FlatTerrain, GridTerrain
from kns_service.nav.filter import FilterConfig, NavFilter
from kns_service.nav.strapdown import NavState


def _filter(tr, t0=530.0, seconds=2.0):
    """A full-config filter fed with ideal increments from t0 (in a turn) for a while."""
    t, dth, dv = tr.imu_increments(100.0, t_end_s=t0 + seconds)
    k0 = int(t0 * 100)
    st = tr.state_at(t[k0:k0 + 1])
    nav = NavState.broadcast(NavState(st.lat_rad[0], st.lon_rad[0], st.h_m[0], st.v_n_mps[0],
                                      st.q_nb[0]), 1)
    f = NavFilter(FilterConfig(), nav, 0.01, t0_s=t[k0])
    f.est.extra["gamma"][:] = np.radians([0.3, -0.2, 0.5])
    f.est.extra["k_rvs"][:] = 0.002
    for k in range(k0, len(dth)):
        f.propagate(dth[k], dv[k], 0.01)
    return f


@pytest.mark.parametrize("block,eps,t0", [("dv", 0.02, 530.0), ("gamma", 2e-4, 530.0),
                                          ("tau_rvs", 0.01, 505.0), ("k_rvs", 1e-3, 530.0)])
def test_doppler_H_matches_finite_differences(paper_gnss_trajectory, block, eps, t0):
    """In a turn (530 s) and, for the latency, while accelerating (505 s)."""
    f0 = _filter(paper_gnss_trajectory, t0)
    L, t_s = f0.layout, f0.t_s
    y0 = np.array([60.0]), np.array([1.0])
    z0, H, _, _ = doppler_measurement(f0, L, t_s, *y0, DopplerConfig())
    for i in range(L[block].stop - L[block].start):
        f = _filter(paper_gnss_trajectory, t0)
        # feedback of -eps: INS error +eps, sensor estimate -eps (its residual +eps)
        f.x[:, L[block].start + i] = -eps
        f.feedback()
        z, _, _, _ = doppler_measurement(f, L, t_s, *y0, DopplerConfig())
        fd = (z - z0)[0] / eps
        col = H[0, :, L[block].start + i]
        assert np.abs(col).max() > 1e-2                       # the case has a signal
        assert np.allclose(fd, col, rtol=0.03, atol=2e-3 * max(1.0, np.abs(col).max())), \
            (block, i, fd, col)


def test_doppler_attitude_H_matches_finite_differences(paper_gnss_trajectory):
    f0 = _filter(paper_gnss_trajectory)
    L, t_s = f0.layout, f0.t_s
    y0 = np.array([60.0]), np.array([1.0])
    z0, H, _, _ = doppler_measurement(f0, L, t_s, *y0, DopplerConfig())
    eps = 3e-3                                # above the history-correction threshold
    for i in range(3):
        z = []
        for sign in (1.0, -1.0):
            f = _filter(paper_gnss_trajectory)
            f.x[:, L["psi"].start + i] = -sign * eps
            f.feedback()                      # rotates the solution and its history
            z.append(doppler_measurement(f, L, t_s, *y0, DopplerConfig())[0])
        fd = (z[0] - z[1])[0] / (2 * eps)     # central: second-order terms cancel
        static = H[0, :, L["psi"].start + i]
        # the latency term -tau M [f x] describes error growth, not a static sensitivity
        assert np.allclose(fd, static - _latency_term(f0, t_s)[:, i], atol=0.05), (i, fd)


def _latency_term(f, t_s):
    from kns_service.aiding.rvs_velocity import doppler_prediction
    from kns_service.nav.attitude import skew
    _, M, _, _, _, f_n, _, tau, _ = doppler_prediction(f, t_s)
    return (-tau[:, None, None] * (M @ skew(f_n)))[0, :2, :]


def test_radar_altitude_H_with_sloped_terrain(paper_gnss_trajectory, tmp_path):
    grid = tmp_path / "hill.asc"
    z = np.add.outer(np.linspace(400, 0, 21), np.linspace(0, 200, 21))   # north row first
    grid.write_text("ncols 21\nnrows 21\nxllcorner 43.0\nyllcorner 55.5\ncellsize 0.1\n"
                    + "\n".join(" ".join(f"{v:.1f}" for v in row) for row in z))
    terrain = GridTerrain.from_esri_ascii(grid)
    f0 = _filter(paper_gnss_trajectory)
    L, t_s, cfg = f0.layout, f0.t_s, RadarAltitudeConfig()
    z0, H, R, ok = radar_altitude_measurement(f0, L, t_s, np.array([800.0]), terrain, cfg)
    assert ok[0] and np.isclose(np.sqrt(R[0, 0, 0]), (0.7 + 0.03 * 800) / 3)
    for i, eps in enumerate((20.0, 20.0, 1.0)):
        f = _filter(paper_gnss_trajectory)
        f.x[:, L["dr"].start + i] = -eps
        f.feedback()
        z, _, _, _ = radar_altitude_measurement(f, L, t_s, np.array([800.0]), terrain, cfg)
        assert np.isclose((z - z0)[0, 0] / eps, H[0, 0, L["dr"].start + i], rtol=0.02,
                          atol=1e-6), i


def test_terrain_grid_bilinear(tmp_path):
    grid = tmp_path / "t.asc"
    grid.write_text("ncols 2\nnrows 2\nxllcorner 10\nyllcorner 50\ncellsize 1\n"
                    "NODATA_value -9999\n100 200\n0 100\n")
    t = GridTerrain.from_esri_ascii(grid)
    # cell centres: (50.5, 10.5) = 0, (50.5, 11.5) = 100, (51.5, 10.5) = 100, (51.5, 11.5) = 200
    assert np.isclose(t.elevation_m(np.radians(51.0), np.radians(11.0)), 100.0)
    assert np.isclose(t.elevation_m(np.radians(50.5), np.radians(10.5)), 0.0)
    assert np.isclose(FlatTerrain(42.0).elevation_m(0.1, 0.2), 42.0)
    bad = tmp_path / "bad.asc"
    bad.write_text("ncols 2\nnrows 2\nxllcorner 10\nyllcorner 50\ncellsize 1\n1 2 3\n")
    from kns_service.configschema import ConfigError
    with pytest.raises(ConfigError, match="3 values"):
        GridTerrain.from_esri_ascii(bad)


@pytest.mark.parametrize("h_m", [10.0, 100.0, 1000.0])
def test_rvs_noise_model_three_sigma_levels(h_m):
    assert np.isclose(3 * RadarAltitudeConfig().sigma_m(h_m), 0.7 + 0.03 * h_m)
    for v in (0.0, 40.0, 80.0):
        assert np.isclose(3 * DopplerConfig().sigma_mps(v), 0.5 + 0.005 * v)
