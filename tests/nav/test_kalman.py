"""Kalman engine against filterpy as an oracle; gating and covariance guards."""
import numpy as np
from filterpy.kalman import KalmanFilter

from kns_service.nav.kalman import chi2_gate, guard_covariance, predict, transition, update


def _random_spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def test_predict_update_match_filterpy(rng):
    B, n, m = 5, 6, 3
    for trial in range(10):
        F = np.stack([np.eye(n) + 0.1 * rng.normal(size=(n, n)) for _ in range(B)])
        Q = _random_spd(rng, n) * 0.01
        H = rng.normal(size=(B, m, n))
        R = _random_spd(rng, m)
        x = rng.normal(size=(B, n))
        P = np.stack([_random_spd(rng, n) for _ in range(B)])
        z = rng.normal(size=(B, m))
        xp, Pp = predict(x, P, F, Q)
        innov = z - np.einsum("bij,bj->bi", H, xp)
        xu, Pu, nis, acc = update(xp, Pp, innov, H, R)
        assert acc.all()
        for b in range(B):
            kf = KalmanFilter(dim_x=n, dim_z=m)
            kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = x[b].copy(), P[b].copy(), F[b], Q, H[b], R
            kf.predict()
            assert np.allclose(kf.x, xp[b]) and np.allclose(kf.P, Pp[b])
            kf.update(z[b])
            assert np.allclose(kf.x, xu[b], atol=1e-10)
            assert np.allclose(kf.P, Pu[b], atol=1e-10)
            assert np.isclose(nis[b], kf.y @ np.linalg.solve(kf.S, kf.y))


def test_gate_rejects_and_mask_skips(rng):
    n, m = 4, 2
    P = np.broadcast_to(np.eye(n), (3, n, n)).copy()
    H = np.broadcast_to(np.eye(m, n), (3, m, n)).copy()
    R = np.eye(m)
    x = np.zeros((3, n))
    innov = np.array([[0.5, -0.5], [50.0, 0.0], [0.1, 0.1]])
    gate = chi2_gate(m, 0.9999)
    x2, P2, nis, acc = update(x, P, innov, H, R, gate, mask=np.array([True, True, False]))
    assert acc.tolist() == [True, False, False]
    assert np.all(x2[1:] == 0) and np.all(P2[1:] == P[1:])
    assert nis[1] > gate > nis[0]


def test_transition_against_matrix_exponential(rng):
    from scipy.linalg import expm
    F = 0.05 * rng.normal(size=(1, 5, 5))
    Phi = transition(F, 0.1)
    assert np.allclose(Phi[0], expm(F[0] * 0.1), atol=1e-6)


def test_guard_lifts_indefinite_covariance():
    P = np.array([[[1.0, 2.0], [2.0, 1.0]], [[1.0, 0.0], [0.0, 2.0]]])
    P[0, 0, 0] = -1e-3
    G = guard_covariance(P.copy())
    assert np.all(np.linalg.eigvalsh(G) > 0)
    assert np.allclose(G[1], [[1, 0], [0, 2]])


def test_block_predict_equals_dense_predict(rng):
    from kns_service.nav.kalman import predict_blocks
    B, m, r = 3, 5, 4
    Phi_i = np.eye(m) + 0.1 * rng.normal(size=(B, m, m))
    Phi_r = np.eye(r) + 0.1 * rng.normal(size=(r, r))
    Phi = np.zeros((B, m + r, m + r))
    Phi[:, :m, :m], Phi[:, m:, m:] = Phi_i, Phi_r
    q = rng.random(m + r)
    P = np.stack([_random_spd(rng, m + r) for _ in range(B)])
    x = rng.normal(size=(B, m + r))
    xd, Pd = predict(x, P, Phi, np.diag(q * 0.1))
    xb, Pb = predict_blocks(x, P.copy(), Phi_i, Phi_r, q, 0.1)
    assert np.allclose(xd, xb) and np.allclose(Pd, Pb)


def test_frozen_states_get_no_correction_and_joseph_holds(rng):
    B, n, m = 4, 6, 2
    P = np.stack([_random_spd(rng, n) for _ in range(B)])
    H = rng.normal(size=(B, m, n))
    R = np.eye(m) * 0.5
    innov = rng.normal(size=(B, m))
    x2, P2, _, acc = update(np.zeros((B, n)), P, innov, H, R, frozen=[1, 2])
    assert acc.all() and np.all(x2[:, [1, 2]] == 0)
    # the expanded form equals the textbook Joseph form for this sub-optimal gain
    S = H @ P @ np.swapaxes(H, -1, -2) + R
    K = P @ np.swapaxes(H, -1, -2) @ np.linalg.inv(S)
    K[:, [1, 2], :] = 0.0
    I_KH = np.eye(n) - K @ H
    joseph = I_KH @ P @ np.swapaxes(I_KH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    assert np.allclose(P2, joseph, atol=1e-10)
    assert np.allclose(P2[:, [1, 2]][:, :, [1, 2]], P[:, [1, 2]][:, :, [1, 2]])


def test_small_inverse_matches_lapack(rng):
    """The cofactor inverse of 1x1 to 3x3 innovation covariances against LAPACK; a
    singular one gives non-finite elements, not an exception."""
    from kns_service.nav.kalman import inverse
    for m in (1, 2, 3, 4):
        S = np.stack([_random_spd(rng, m) for _ in range(6)])
        assert np.allclose(inverse(S), np.linalg.inv(S), rtol=1e-12, atol=0)
        assert np.allclose(inverse(S[:1]) @ S[:1], np.eye(m), atol=1e-13)
    assert not np.isfinite(inverse(np.zeros((1, 2, 2)))).all()
