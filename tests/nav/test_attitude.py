"""Attitude math: round trips, conventions and Jacobians by finite differences."""
import numpy as np
import pytest

from kns_service.nav import attitude as att


@pytest.fixture
def eulers(rng):
    return rng.uniform(-1, 1, (500, 3)) * [np.pi, 1.5, np.pi]


def test_euler_quat_dcm_round_trips(eulers):
    C = att.euler_to_dcm(eulers)
    q = att.euler_to_quat(eulers)
    assert np.allclose(att.quat_to_dcm(q), C, atol=1e-14)
    assert np.allclose(att.dcm_to_euler(C), eulers, atol=1e-12)
    assert np.allclose(att.quat_to_dcm(att.dcm_to_quat(C)), C, atol=1e-14)
    assert np.allclose(C @ np.swapaxes(C, -1, -2), np.eye(3), atol=1e-14)


def test_dcm_to_quat_near_180_degrees():
    # trace close to -1 exercises the non-scalar branches of Shepperd's method
    phi = np.array([[np.pi - 1e-9, 0, 0], [0, np.pi, 0], [0, 0, -np.pi + 1e-3],
                    [2.0, 2.0, 0.5]])
    C = att.rotvec_to_dcm(phi)
    assert np.allclose(att.quat_to_dcm(att.dcm_to_quat(C)), C, atol=1e-12)


def test_rotvec_round_trip_and_small_angles(rng):
    phi = rng.normal(size=(500, 3))
    phi *= (np.pi - 1e-3) * np.minimum(np.linalg.norm(phi, axis=-1, keepdims=True), 1) / \
        np.linalg.norm(phi, axis=-1, keepdims=True)
    assert np.allclose(att.quat_to_rotvec(att.rotvec_to_quat(phi)), phi, atol=1e-12)
    tiny = np.array([1e-9, -2e-9, 3e-10])
    assert np.allclose(att.quat_to_rotvec(att.rotvec_to_quat(tiny)), tiny, rtol=1e-9)
    assert np.allclose(att.rotvec_to_dcm(tiny), np.eye(3) + att.skew(tiny), atol=1e-17)


def test_conventions_yaw_rotates_north_to_east():
    C_nb = att.euler_to_dcm(np.array([0, 0, np.pi / 2]))
    assert np.allclose(C_nb @ [1, 0, 0], [0, 1, 0])          # nose points east
    C_nb = att.euler_to_dcm(np.array([0, np.radians(10), 0]))
    assert (C_nb @ [1, 0, 0])[2] < 0                            # nose up: forward has -Down
    q = att.euler_to_quat(np.array([0.3, -0.2, 1.0]))
    v = np.array([1.0, 2.0, 3.0])
    assert np.allclose(att.quat_rotate(q, v), att.quat_to_dcm(q) @ v)
    assert np.allclose(att.quat_to_dcm(att.quat_mul(q, att.quat_conj(q))), np.eye(3))


def test_skew_and_cross_agree(rng):
    a, b = rng.normal(size=(2, 50, 3))
    assert np.allclose(att.cross(a, b), np.cross(a, b))
    assert np.allclose(att.matvec(att.skew(a), b), np.cross(a, b))


def _fd_jacobian(f, x, eps=1e-6):
    cols = [(f(x + eps * e) - f(x - eps * e)) / (2 * eps) for e in np.eye(len(x))]
    return np.stack(cols, axis=-1)


def test_right_jacobian_by_finite_differences(rng):
    for _ in range(20):
        phi = rng.normal(size=3) * rng.uniform(0.01, 2.5)
        C0 = att.rotvec_to_dcm(phi)
        # body perturbation delta with exp(phi + d) = exp(phi) exp(delta): delta = rotvec(C0^T C)
        J_fd = _fd_jacobian(lambda p: att.dcm_to_rotvec(C0.T @ att.rotvec_to_dcm(p)), phi)
        assert np.allclose(J_fd, att.rotvec_right_jacobian(phi), atol=1e-8)
    assert np.allclose(att.rotvec_right_jacobian(np.zeros(3)), np.eye(3))


def test_euler_rate_matrix_by_finite_differences(eulers, rng):
    for e in eulers[:20]:
        e = e * [1, 0.6, 1]                                     # away from gimbal lock
        de = rng.normal(size=3)
        h = 1e-6
        C1, C0 = att.euler_to_dcm(e + h * de), att.euler_to_dcm(e - h * de)
        Cdot = (C1 - C0) / (2 * h)
        W = att.euler_to_dcm(e).T @ Cdot                        # C^T C' = [omega_nb_b x]
        omega = np.array([W[2, 1], W[0, 2], W[1, 0]])
        assert np.allclose(omega, att.euler_rates_to_body_rate(e, de), atol=1e-7)


def test_rotation_of_vector_jacobian(rng):
    # d(C(phi) v)/dphi at phi = 0 is -[v x]
    v = rng.normal(size=3)
    J = _fd_jacobian(lambda p: att.rotvec_to_dcm(p) @ v, np.zeros(3))
    assert np.allclose(J, -att.skew(v), atol=1e-9)


def test_attitude_error_psi_convention(rng):
    C_true = att.euler_to_dcm(rng.uniform(-1, 1, 3))
    psi = np.radians([0.1, -0.2, 0.3])
    C_est = (np.eye(3) - att.skew(psi)) @ C_true
    C_est = att.orthonormalize_dcm(att.orthonormalize_dcm(C_est))
    assert np.allclose(att.attitude_error_psi(C_est, C_true), psi, rtol=1e-3, atol=1e-9)


def test_normalisation():
    q = att.quat_normalize(np.array([[-2.0, 0, 0, 0], [1, 1, 1, 1]]))
    assert np.allclose(np.linalg.norm(q, axis=-1), 1)
    assert np.all(q[:, 0] >= 0)
    C = att.euler_to_dcm(np.array([0.1, 0.2, 0.3])) * (1 + 1e-4)
    C2 = att.orthonormalize_dcm(C)
    assert np.abs(C2.T @ C2 - np.eye(3)).max() < 1e-7
    assert np.allclose(att.wrap_pi(np.array([3 * np.pi, -np.pi / 2])), [-np.pi, -np.pi / 2])


def test_compiled_kernels_match_the_formulas_for_any_batch_shape(rng):
    """The compiled quaternion/DCM/skew kernels against the plain numpy formulas, on one
    realization, a batch and a (2, 5) batch; broadcasting in quat_mul."""
    for shape in [(), (1,), (7,), (2, 5)]:
        q = att.quat_normalize(rng.normal(size=shape + (4,)))
        p = rng.normal(size=shape + (4,))
        v = rng.normal(size=shape + (3,)) * 0.3
        w, x, y, z = np.moveaxis(q, -1, 0)
        C = np.stack([np.stack([w*w + x*x - y*y - z*z, 2*(x*y - w*z), 2*(x*z + w*y)], -1),
                      np.stack([2*(x*y + w*z), w*w - x*x + y*y - z*z, 2*(y*z - w*x)], -1),
                      np.stack([2*(x*z - w*y), 2*(y*z + w*x), w*w - x*x - y*y + z*z], -1)], -2)
        assert np.array_equal(att.quat_to_dcm(q), C)
        pu = att.quat_normalize(p)
        assert np.allclose(att.quat_to_dcm(att.quat_mul(pu, q)), att.quat_to_dcm(pu) @ C,
                           atol=1e-14)                      # C(p q) = C(p) C(q)
        n = np.linalg.norm(p, axis=-1, keepdims=True)
        assert np.array_equal(att.quat_normalize(p), np.where(p[..., :1] < 0, -(p / n), p / n))
        assert np.allclose(att.skew(v) @ v[..., None], 0.0)
        assert np.allclose(att.quat_to_dcm(att.rotvec_to_quat(v)), _exp_so3(v), atol=1e-14)
    one = att.quat_mul(q[0, 0], q)                       # (4,) broadcast against (2, 5, 4)
    assert np.array_equal(one, att.quat_mul(np.broadcast_to(q[0, 0], q.shape), q))


def _exp_so3(v):
    """exp([v x]) by Rodrigues' formula."""
    a = np.linalg.norm(v, axis=-1)[..., None, None]
    K = att.skew(v / np.where(a[..., 0] > 0, a[..., 0], 1.0))
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * (K @ K)
