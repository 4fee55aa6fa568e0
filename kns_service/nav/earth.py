"""WGS-84 Earth model: radii of curvature, normal gravity, Earth and transport rates."""
from __future__ import annotations

import numpy as np
from numba import njit

A_M = 6378137.0                      # semi-major axis
F = 1.0 / 298.257223563              # flattening
E2 = F * (2.0 - F)                   # first eccentricity squared
B_M = A_M * (1.0 - F)                # semi-minor axis
OMEGA_IE_RADPS = 7.292115e-5         # Earth rotation rate
G0_MPS2 = 9.80665                    # standard gravity (the g of "mg" and of bank angles)
GM_M3PS2 = 3.986004418e14            # geocentric gravitational constant
G_EQUATOR_MPS2 = 9.7803253359        # normal gravity on the equator
G_POLE_MPS2 = 9.8321849378           # normal gravity at the poles
_K_SOMIGLIANA = (B_M * G_POLE_MPS2) / (A_M * G_EQUATOR_MPS2) - 1.0
_M = OMEGA_IE_RADPS**2 * A_M**2 * B_M / GM_M3PS2


def radii_m(lat_rad):
    """Meridian radius R_N and prime-vertical radius R_E (m) at geodetic latitude."""
    s2 = np.sin(lat_rad) ** 2
    w = 1.0 - E2 * s2
    r_e = A_M / np.sqrt(w)
    r_n = r_e * (1.0 - E2) / w
    return r_n, r_e


def gravity_mps2(lat_rad, h_m):
    """Magnitude of normal gravity (m/s^2): Somigliana on the ellipsoid with the
    second-order free-air height term (WGS-84, NIMA TR8350.2 eq. 4-1 and 4-3)."""
    s2 = np.sin(lat_rad) ** 2
    g0 = G_EQUATOR_MPS2 * (1.0 + _K_SOMIGLIANA * s2) / np.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 / A_M * (1.0 + F + _M - 2.0 * F * s2) * h_m + 3.0 * h_m**2 / A_M**2)


def gravity_n(lat_rad, h_m):
    """Normal gravity vector in NED (m/s^2); the deflection (north) term is neglected."""
    g = np.asarray(gravity_mps2(lat_rad, h_m), dtype=float)
    out = np.zeros(g.shape + (3,))
    out[..., 2] = g
    return out


def omega_ie_n(lat_rad):
    """Earth rate resolved in NED (rad/s)."""
    lat = np.asarray(lat_rad, dtype=float)
    out = np.zeros(lat.shape + (3,))
    out[..., 0] = OMEGA_IE_RADPS * np.cos(lat)
    out[..., 2] = -OMEGA_IE_RADPS * np.sin(lat)
    return out


def omega_en_n(lat_rad, h_m, v_n):
    """Transport rate (rate of n relative to e) resolved in NED (rad/s)."""
    r_n, r_e = radii_m(lat_rad)
    v_n = np.asarray(v_n, dtype=float)
    out = np.empty(v_n.shape)
    out[..., 0] = v_n[..., 1] / (r_e + h_m)
    out[..., 1] = -v_n[..., 0] / (r_n + h_m)
    out[..., 2] = -v_n[..., 1] * np.tan(lat_rad) / (r_e + h_m)
    return out


def lla_rates(lat_rad, h_m, v_n):
    """Time derivatives (lat', lon', h') in rad/s, rad/s, m/s of geodetic position."""
    r_n, r_e = radii_m(lat_rad)
    v_n = np.asarray(v_n, dtype=float)
    lat_dot = v_n[..., 0] / (r_n + h_m)
    lon_dot = v_n[..., 1] / ((r_e + h_m) * np.cos(lat_rad))
    return lat_dot, lon_dot, -v_n[..., 2]


def lla_to_ecef(lat_rad, lon_rad, h_m):
    """Geodetic position to ECEF coordinates (m), shape (..., 3)."""
    _, r_e = radii_m(lat_rad)
    cl, sl = np.cos(lat_rad), np.sin(lat_rad)
    out = np.empty(np.shape(lat_rad) + (3,))
    out[..., 0] = (r_e + h_m) * cl * np.cos(lon_rad)
    out[..., 1] = (r_e + h_m) * cl * np.sin(lon_rad)
    out[..., 2] = (r_e * (1.0 - E2) + h_m) * sl
    return out


def C_ne(lat_rad, lon_rad):
    """Rotation projecting ECEF vectors onto NED at the given latitude/longitude."""
    sl, cl = np.sin(lat_rad), np.cos(lat_rad)
    so, co = np.sin(lon_rad), np.cos(lon_rad)
    out = np.empty(np.shape(lat_rad) + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2] = -sl * co, -sl * so, cl
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2] = -so, co, 0.0
    out[..., 2, 0], out[..., 2, 1], out[..., 2, 2] = -cl * co, -cl * so, -sl
    return out


def ned_offset_m(lat_rad, lon_rad, h_m, lat0_rad, lon0_rad, h0_m):
    """NED position (m) of a point relative to a reference, exact via ECEF."""
    d_e = lla_to_ecef(lat_rad, lon_rad, h_m) - lla_to_ecef(lat0_rad, lon0_rad, h0_m)
    return np.einsum("...ij,...j->...i", C_ne(lat0_rad, lon0_rad), d_e)


def position_error_ned_m(lat_rad, lon_rad, h_m, lat_true_rad, lon_true_rad, h_true_m):
    """Position error (estimate minus truth) in NED metres, small-offset form."""
    r_n, r_e = radii_m(lat_true_rad)
    out = np.empty(np.broadcast(lat_rad, lat_true_rad).shape + (3,))
    out[..., 0] = (lat_rad - lat_true_rad) * (r_n + h_true_m)
    out[..., 1] = (lon_rad - lon_true_rad) * (r_e + h_true_m) * np.cos(lat_true_rad)
    out[..., 2] = -(h_m - h_true_m)
    return out


# Scalar forms of the same formulas, compiled for the mechanization kernel (strapdown.py).
@njit(cache=True)
def radii_scalar_m(lat_rad: float):
    """(R_N, R_E) in m at one latitude; see :func:`radii_m`."""
    w = 1.0 - E2 * np.sin(lat_rad) ** 2
    r_e = A_M / np.sqrt(w)
    return r_e * (1.0 - E2) / w, r_e


@njit(cache=True)
def gravity_scalar_mps2(lat_rad: float, h_m: float) -> float:
    """Normal gravity magnitude in m/s^2 at one point; see :func:`gravity_mps2`."""
    s2 = np.sin(lat_rad) ** 2
    g0 = G_EQUATOR_MPS2 * (1.0 + _K_SOMIGLIANA * s2) / np.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 / A_M * (1.0 + F + _M - 2.0 * F * s2) * h_m + 3.0 * h_m**2 / A_M**2)
