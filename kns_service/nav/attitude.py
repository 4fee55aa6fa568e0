"""Attitude math on batches: quaternions, DCMs, Euler angles, rotation vectors.

Quaternions are scalar first, ``q = [w, x, y, z]``; ``q_ab`` and ``C_ab`` project vectors
from frame b to frame a. Euler angles are ``[roll, pitch, yaw]`` (ZYX).

The functions the filter calls for every realization at every step (skew, quat_mul,
quat_normalize, quat_to_dcm, rotvec_to_quat) loop over the flattened batch in compiled
code (numba): on one realization numpy's per-call overhead would be most of their cost.
Their kernels (``*_rows``, on (N, ...) rows) and the scalar kernels :func:`quat_mul4`,
:func:`rotvec_quat4` and :func:`rotate4` are also called from other compiled code (the
mechanization, the filter's feedback, the output predictor).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


def _rows(a, width: int):
    """``a`` (..., width) as a contiguous (N, width) float array (a view when it can be)."""
    return np.ascontiguousarray(a, dtype=float).reshape(-1, width)


def as_batch(a, shape: tuple[int, ...]):
    """``a`` as a contiguous float array of ``shape`` for a compiled kernel: itself when it
    is one already, reshaped when it has that many elements, else broadcast (a copy)."""
    a = np.asarray(a, dtype=float)
    if a.shape != shape:
        a = a.reshape(shape) if a.size == math.prod(shape) else np.broadcast_to(a, shape)
    return np.ascontiguousarray(a)


def _broadcast(a, b):
    """The float arrays ``a``, ``b`` broadcast to one shape (unchanged when they share it)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape == b.shape:
        return a, b, a.shape
    shape = np.broadcast_shapes(a.shape, b.shape)
    return np.broadcast_to(a, shape), np.broadcast_to(b, shape), shape


def skew(v):
    """Cross-product matrix [v x], shape (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    out = np.empty(v.shape + (3,))
    skew_rows(_rows(v, 3), out.reshape(-1, 3, 3))
    return out


@njit(cache=True, error_model="numpy")
def skew_rows(v, out):
    """Cross-product matrix [v x] of each row v (N, 3) into out (N, 3, 3), in v's frame
    and units."""
    for k in range(v.shape[0]):
        x, y, z = v[k, 0], v[k, 1], v[k, 2]
        out[k, 0, 0], out[k, 0, 1], out[k, 0, 2] = 0.0, -z, y
        out[k, 1, 0], out[k, 1, 1], out[k, 1, 2] = z, 0.0, -x
        out[k, 2, 0], out[k, 2, 1], out[k, 2, 2] = -y, x, 0.0


def cross(a, b):
    """Cross product a x b along the last axis (faster than np.cross on small batches)."""
    out = np.empty(np.broadcast_shapes(np.shape(a), np.shape(b)))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def matvec(C, v):
    """C @ v for batches of 3x3 matrices and 3-vectors."""
    return np.einsum("...ij,...j->...i", C, v)


def quat_mul(p, q):
    """Hamilton product p * q; ``q_ac = quat_mul(q_ab, q_bc)``."""
    p, q, shape = _broadcast(p, q)
    out = np.empty(shape)
    quat_mul_rows(_rows(p, 4), _rows(q, 4), out.reshape(-1, 4))
    return out


@njit(cache=True, error_model="numpy")
def quat_mul_rows(p, q, out):
    """Hamilton product p * q row by row (scalar-first, (N, 4)): q_ac of q_ab and q_bc;
    out may be p or q."""
    for k in range(p.shape[0]):
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = quat_mul4(
            p[k, 0], p[k, 1], p[k, 2], p[k, 3], q[k, 0], q[k, 1], q[k, 2], q[k, 3])


@njit(cache=True, error_model="numpy")
def quat_mul4(a0, a1, a2, a3, b0, b1, b2, b3):
    """Hamilton product a * b of two scalar-first quaternions given by their components
    (q_ac of q_ab and q_bc), as a 4-tuple."""
    return (a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0)


@njit(cache=True, error_model="numpy")
def rotate4(q0, q1, q2, q3, x, y, z):
    """The vector (x, y, z) of frame b projected to frame a by the unit quaternion q_ab
    (C_ab v, as a 3-tuple in v's units; b -> n for q_nb)."""
    tx = 2.0 * (q2 * z - q3 * y)
    ty = 2.0 * (q3 * x - q1 * z)
    tz = 2.0 * (q1 * y - q2 * x)
    return (x + q0 * tx + q2 * tz - q3 * ty,
            y + q0 * ty + q3 * tx - q1 * tz,
            z + q0 * tz + q1 * ty - q2 * tx)


def quat_conj(q):
    """Conjugate (inverse of a unit quaternion): q_ba from q_ab."""
    out = np.array(q, dtype=float)
    out[..., 1:] *= -1.0
    return out


def quat_normalize(q):
    """Unit quaternion with non-negative scalar part."""
    q = np.asarray(q, dtype=float)
    out = np.empty(q.shape)
    quat_normalize_rows(_rows(q, 4), out.reshape(-1, 4))
    return out


@njit(cache=True, error_model="numpy")
def quat_normalize_rows(q, out):
    """Each row of q (N, 4) divided by its norm, its sign chosen for a non-negative scalar
    part (the same rotation); out may be q."""
    for k in range(q.shape[0]):
        n = np.sqrt(q[k, 0] * q[k, 0] + q[k, 1] * q[k, 1] + q[k, 2] * q[k, 2]
                    + q[k, 3] * q[k, 3])
        sign = -1.0 if q[k, 0] / n < 0.0 else 1.0
        for i in range(4):
            out[k, i] = sign * (q[k, i] / n)


def quat_to_dcm(q):
    """DCM C_ab of a unit quaternion q_ab."""
    q = np.asarray(q, dtype=float)
    out = np.empty(q.shape[:-1] + (3, 3))
    quat_to_dcm_rows(_rows(q, 4), out.reshape(-1, 3, 3))
    return out


@njit(cache=True, error_model="numpy")
def quat_to_dcm_rows(q, out):
    """DCM C_ab (N, 3, 3) of each unit quaternion q_ab (N, 4, scalar first) into out."""
    for k in range(q.shape[0]):
        w, x, y, z = q[k, 0], q[k, 1], q[k, 2], q[k, 3]
        out[k, 0, 0] = w * w + x * x - y * y - z * z
        out[k, 0, 1] = 2.0 * (x * y - w * z)
        out[k, 0, 2] = 2.0 * (x * z + w * y)
        out[k, 1, 0] = 2.0 * (x * y + w * z)
        out[k, 1, 1] = w * w - x * x + y * y - z * z
        out[k, 1, 2] = 2.0 * (y * z - w * x)
        out[k, 2, 0] = 2.0 * (x * z - w * y)
        out[k, 2, 1] = 2.0 * (y * z + w * x)
        out[k, 2, 2] = w * w - x * x - y * y + z * z


def dcm_to_quat(C):
    """Unit quaternion q_ab of a DCM C_ab (Shepperd's method, stable for any rotation)."""
    C = np.asarray(C, dtype=float)
    tr = C[..., 0, 0] + C[..., 1, 1] + C[..., 2, 2]
    cand = np.stack([tr, C[..., 0, 0], C[..., 1, 1], C[..., 2, 2]], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(C.shape[:-2] + (4,))
    # each branch divides by the largest of the four squared components
    w4 = np.sqrt(np.maximum(1.0 + 2.0 * cand[..., 0] - tr, 0.0)) * 2.0  # 4w when k == 0
    x4 = np.sqrt(np.maximum(1.0 + 2.0 * cand[..., 1] - tr, 0.0)) * 2.0
    y4 = np.sqrt(np.maximum(1.0 + 2.0 * cand[..., 2] - tr, 0.0)) * 2.0
    z4 = np.sqrt(np.maximum(1.0 + 2.0 * cand[..., 3] - tr, 0.0)) * 2.0
    d21 = C[..., 2, 1] - C[..., 1, 2]
    d02 = C[..., 0, 2] - C[..., 2, 0]
    d10 = C[..., 1, 0] - C[..., 0, 1]
    s01 = C[..., 0, 1] + C[..., 1, 0]
    s02 = C[..., 0, 2] + C[..., 2, 0]
    s12 = C[..., 1, 2] + C[..., 2, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        branches = [
            np.stack([w4 / 4, d21 / w4, d02 / w4, d10 / w4], axis=-1),
            np.stack([d21 / x4, x4 / 4, s01 / x4, s02 / x4], axis=-1),
            np.stack([d02 / y4, s01 / y4, y4 / 4, s12 / y4], axis=-1),
            np.stack([d10 / z4, s02 / z4, s12 / z4, z4 / 4], axis=-1),
        ]
    for i, b in enumerate(branches):
        q = np.where((k == i)[..., None], b, q)
    return quat_normalize(q)


def euler_to_dcm(euler_rad):
    """C_nb from Euler angles [roll, pitch, yaw] (rad), C_nb = Rz(yaw) Ry(pitch) Rx(roll)."""
    e = np.asarray(euler_rad, dtype=float)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    out = np.empty(e.shape[:-1] + (3, 3))
    out[..., 0, 0] = cp * cy
    out[..., 0, 1] = sr * sp * cy - cr * sy
    out[..., 0, 2] = cr * sp * cy + sr * sy
    out[..., 1, 0] = cp * sy
    out[..., 1, 1] = sr * sp * sy + cr * cy
    out[..., 1, 2] = cr * sp * sy - sr * cy
    out[..., 2, 0] = -sp
    out[..., 2, 1] = sr * cp
    out[..., 2, 2] = cr * cp
    return out


def dcm_to_euler(C):
    """Euler angles [roll, pitch, yaw] (rad) of C_nb; yaw in (-pi, pi]."""
    C = np.asarray(C, dtype=float)
    out = np.empty(C.shape[:-2] + (3,))
    out[..., 0] = np.arctan2(C[..., 2, 1], C[..., 2, 2])
    out[..., 1] = -np.arcsin(np.minimum(np.maximum(C[..., 2, 0], -1.0), 1.0))
    out[..., 2] = np.arctan2(C[..., 1, 0], C[..., 0, 0])
    return out


def euler_to_quat(euler_rad):
    """q_nb from Euler angles [roll, pitch, yaw] (rad)."""
    e = np.asarray(euler_rad, dtype=float)
    cr, sr = np.cos(e[..., 0] / 2), np.sin(e[..., 0] / 2)
    cp, sp = np.cos(e[..., 1] / 2), np.sin(e[..., 1] / 2)
    cy, sy = np.cos(e[..., 2] / 2), np.sin(e[..., 2] / 2)
    out = np.empty(e.shape[:-1] + (4,))
    out[..., 0] = cr * cp * cy + sr * sp * sy
    out[..., 1] = sr * cp * cy - cr * sp * sy
    out[..., 2] = cr * sp * cy + sr * cp * sy
    out[..., 3] = cr * cp * sy - sr * sp * cy
    return quat_normalize(out)


def quat_to_euler(q):
    """Euler angles [roll, pitch, yaw] (rad) of q_nb."""
    return dcm_to_euler(quat_to_dcm(q))


def rotvec_to_quat(phi):
    """Quaternion of the rotation vector phi (rad); series expansion near zero."""
    phi = np.asarray(phi, dtype=float)
    out = np.empty(phi.shape[:-1] + (4,))
    rotvec_to_quat_rows(_rows(phi, 3), out.reshape(-1, 4))
    return out


@njit(cache=True, error_model="numpy")
def rotvec_to_quat_rows(phi, out):
    """Quaternion (N, 4, scalar first) of each rotation vector phi (N, 3, rad) into out:
    :func:`rotvec_quat4` row by row."""
    for k in range(phi.shape[0]):
        out[k, 0], out[k, 1], out[k, 2], out[k, 3] = rotvec_quat4(phi[k, 0], phi[k, 1],
                                                                  phi[k, 2])


@njit(cache=True, error_model="numpy")
def rotvec_quat4(x, y, z):
    """Quaternion (cos(a/2), sin(a/2)/a (x, y, z)) of the rotation vector (x, y, z) in
    rad, a = its norm, as a 4-tuple; second-order series below a = 1e-4 rad (exact to
    round-off there, and finite at zero)."""
    a2 = x * x + y * y + z * z
    if a2 < 1e-8:
        c, s = 1.0 - a2 / 8.0, 0.5 - a2 / 48.0             # s = sin(a/2) / a
    else:
        a = np.sqrt(a2)
        c, s = np.cos(a / 2.0), np.sin(a / 2.0) / a
    return c, s * x, s * y, s * z


def quat_to_rotvec(q):
    """Rotation vector (rad, |phi| <= pi) of a unit quaternion."""
    q = quat_normalize(q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    a = 2.0 * np.arctan2(s, q[..., 0])
    small = s < 1e-8
    k = np.where(small, 2.0 / q[..., 0], a / np.where(small, 1.0, s))  # a/s -> 2/w as s -> 0
    return k[..., None] * v


def rotvec_to_dcm(phi):
    """DCM exp([phi x]) of a rotation vector (rad)."""
    return quat_to_dcm(rotvec_to_quat(phi))


def dcm_to_rotvec(C):
    """Rotation vector (rad) of a DCM."""
    return quat_to_rotvec(dcm_to_quat(C))


def quat_rotate(q_ab, v_b):
    """v_a = C_ab v_b for a quaternion q_ab."""
    q = np.asarray(q_ab, dtype=float)
    u = q[..., 1:]
    t = 2.0 * cross(u, v_b)
    return v_b + q[..., :1] * t + cross(u, t)


def orthonormalize_dcm(C):
    """Nearest orthonormal matrix (one symmetric correction step, C (3I - C^T C) / 2)."""
    C = np.asarray(C, dtype=float)
    return 0.5 * C @ (3.0 * np.eye(3) - np.swapaxes(C, -1, -2) @ C)


def attitude_error_psi(C_nb_est, C_nb_true):
    """Small-angle attitude error psi_n (rad) with C_nb_est = (I - [psi x]) C_nb_true."""
    return -dcm_to_rotvec(np.asarray(C_nb_est) @ np.swapaxes(C_nb_true, -1, -2))


def wrap_pi(angle_rad):
    """Angle wrapped to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def euler_rates_to_body_rate(euler_rad, euler_rate_radps):
    """Body angular rate omega_nb_b (rad/s) of frame b relative to n from Euler angles
    [roll, pitch, yaw] (rad) and their time derivatives (rad/s)."""
    e = np.asarray(euler_rad, dtype=float)
    d = np.asarray(euler_rate_radps, dtype=float)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    out = np.empty(np.broadcast_shapes(e.shape, d.shape))
    out[..., 0] = d[..., 0] - d[..., 2] * sp
    out[..., 1] = d[..., 1] * cr + d[..., 2] * sr * cp
    out[..., 2] = -d[..., 1] * sr + d[..., 2] * cr * cp
    return out


def rotvec_right_jacobian(phi):
    """Right Jacobian J_r of SO(3): exp([(phi + d) x]) ~= exp([phi x]) exp([(J_r d) x]),
    so J_r maps a rotation-vector rate to the body rate (omega_b = J_r phi')."""
    phi = np.asarray(phi, dtype=float)
    a2 = np.sum(phi * phi, axis=-1)[..., None, None]
    a = np.sqrt(a2)
    small = a2 < 1e-8
    safe_a = np.where(small, 1.0, a)
    c1 = np.where(small, 0.5 - a2 / 24.0, (1.0 - np.cos(safe_a)) / safe_a**2)
    c2 = np.where(small, 1.0 / 6.0 - a2 / 120.0, (safe_a - np.sin(safe_a)) / safe_a**3)
    K = skew(phi)
    return np.eye(3) - c1 * K + c2 * (K @ K)
