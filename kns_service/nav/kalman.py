"""Batched Kalman engine: covariance propagation, Joseph-form update with chi-square
gating, and the guards that keep P symmetric positive definite. Leading axis = batch."""
from __future__ import annotations

import functools

import numpy as np
from numba import njit
from scipy.special import chdtri   # chi-square inverse survival (scipy.stats costs 1 s to import)


def transition(F, dt_s):
    """Transition Phi = I + F dt + (F dt)^2 / 2 from the continuous F (B, n, n)."""
    n = F.shape[-1]
    Fdt = F * dt_s
    Phi = Fdt @ Fdt
    Phi *= 0.5
    Phi += Fdt
    Phi += np.eye(n)
    return Phi


def predict(x, P, Phi, Qd):
    """x <- Phi x, P <- Phi P Phi^T + Qd (symmetrized at the next update)."""
    x = (Phi @ x[..., None])[..., 0]
    P = (Phi @ P) @ np.ascontiguousarray(np.swapaxes(Phi, -1, -2))
    P += Qd
    return x, P


def predict_blocks(x, P, Phi_ins, Phi_static, q_psd, dt_s):
    """Same as :func:`predict` for a block-diagonal transition diag(Phi_ins (B, m, m),
    Phi_static (r, r)), with the process noise Qd = diag(q_psd) dt of a diagonal noise PSD
    q_psd (n,) or (B, n) (the neglected Van Loan terms (F Qc + Qc F^T) dt^2 / 2 are below
    1e-3 of Qd for intervals of 0.1 s and less); P is updated in place. A compiled loop
    over the realizations (:func:`_predict_blocks`)."""
    B, n = x.shape
    q = np.ascontiguousarray(np.broadcast_to(np.asarray(q_psd, dtype=float), (B, n)))
    x_new = np.empty((B, n))
    _predict_blocks(np.ascontiguousarray(x, dtype=float), P,
                    np.ascontiguousarray(Phi_ins, dtype=float),
                    np.ascontiguousarray(Phi_static, dtype=float), q, float(dt_s), x_new)
    return x_new, P


@njit(cache=True, error_model="numpy")
def _predict_blocks(x, P, Phi, Phi_s, q, dt, x_new):
    """Per realization b: x_new[b] = diag(Phi[b], Phi_s) x[b] and, in place, P[b] <-
    diag(Phi[b], Phi_s) P[b] diag(Phi[b], Phi_s)^T + diag(q[b]) dt, as the blocks
    (Phi P_ii) Phi^T, (Phi P_ir) Phi_s^T and its transpose, (Phi_s P_rr) Phi_s^T. Units
    are the states' (x (B, n), P (B, n, n), q (B, n) per second, dt s); Phi (B, m, m) is
    the INS blocks' transition, Phi_s (n - m, n - m) the constant one of the others."""
    # every product as rows of sums of scaled rows (contiguous inner loops); Phi_s's
    # zeros skipped (identity but for the GNSS shaping filter)
    B, n = x.shape
    m = Phi.shape[1]
    r = n - m
    A = np.empty((m, n))                         # Phi_ins @ P[:m, :] (rows of ii and ir)
    S = np.empty((r, r))                         # Phi_static @ P_rr
    FT = np.empty((m, m))
    ST = np.ascontiguousarray(Phi_s.T)
    for b in range(B):
        Pb, F = P[b], Phi[b]
        for i in range(m):
            for j in range(m):
                FT[j, i] = F[i, j]
        A[:] = 0.0
        for i in range(m):
            for k in range(m):
                f = F[i, k]
                for j in range(n):
                    A[i, j] += f * Pb[k, j]
        S[:] = 0.0
        for i in range(r):
            for k in range(r):
                f = Phi_s[i, k]
                if f != 0.0:
                    for j in range(r):
                        S[i, j] += f * Pb[m + k, m + j]
        for i in range(m):
            for j in range(n):
                Pb[i, j] = 0.0
            for k in range(m):
                a = A[i, k]
                for j in range(m):
                    Pb[i, j] += a * FT[k, j]
            for k in range(r):
                a = A[i, m + k]
                for j in range(r):
                    Pb[i, m + j] += a * ST[k, j]
            for j in range(r):
                Pb[m + j, i] = Pb[i, m + j]
        for i in range(r):
            for j in range(r):
                Pb[m + i, m + j] = 0.0
            for k in range(r):
                a = S[i, k]
                for j in range(r):
                    Pb[m + i, m + j] += a * ST[k, j]
        for i in range(n):
            Pb[i, i] += q[b, i] * dt
        for i in range(m):
            acc = 0.0
            for k in range(m):
                acc += F[i, k] * x[b, k]
            x_new[b, i] = acc
        for i in range(r):
            acc = 0.0
            for k in range(r):
                acc += Phi_s[i, k] * x[b, m + k]
            x_new[b, m + i] = acc


def symmetrize(P):
    return 0.5 * (P + np.swapaxes(P, -1, -2))


@functools.lru_cache(maxsize=64)
def chi2_gate(dof: int, probability: float) -> float:
    """Chi-square threshold of the innovation test (e.g. probability 0.9999)."""
    return float(chdtri(dof, 1.0 - probability))


def update(x, P, innov, H, R, gate=None, mask=None, frozen=None):
    """Joseph-form update of the batch. ``innov`` (B, m) is z - H x_prior for the error
    state (z the measured difference), H (B, m, n), R (m, m) or (B, m, m).

    Realizations with ``mask`` False, or whose normalized innovation squared exceeds
    ``gate``, are left untouched. States listed in ``frozen`` (indices) get no correction
    (their gain rows are zeroed: a consider / Schmidt update, still exact in Joseph form).
    Returns (x, P, nis (B,), accepted (B,) bool).
    The Joseph form (I - KH) P (I - KH)^T + K R K^T holds for a sub-optimal gain (frozen
    states, gated realizations) and keeps P symmetric; it is evaluated expanded."""
    B, m = innov.shape
    Ht = np.swapaxes(H, -1, -2)
    PHt = P @ Ht
    S = H @ PHt + R
    S = symmetrize(S)
    Sinv = inverse(S)
    nis = np.einsum("bi,bij,bj->b", innov, Sinv, innov)
    accepted = np.isfinite(nis)
    if mask is not None:
        accepted &= mask
    if gate is not None:
        accepted &= nis <= gate
    if not accepted.any():
        return x, P, nis, accepted
    K = PHt @ Sinv
    if frozen is not None and len(frozen):
        K[:, frozen, :] = 0.0
    # Joseph form (I - KH) P (I - KH)^T + K R K^T, expanded: with PH^T and S = HPH^T + R
    # it is P - K (PH^T)^T - (PH^T) K^T + K S K^T, valid for any gain and O(n^2 m).
    KPH = K @ np.swapaxes(PHt, -1, -2)
    P_new = P - KPH - np.swapaxes(KPH, -1, -2) + (K @ S) @ np.swapaxes(K, -1, -2)
    x_new = x + np.einsum("bij,bj->bi", K, innov)
    if accepted.all():                      # every realization updated (one always is)
        return x_new, symmetrize(P_new), nis, accepted
    acc = accepted[:, None]
    x = np.where(acc, x_new, x)
    P = np.where(acc[:, :, None], symmetrize(P_new), P)
    return x, P, nis, accepted


def inverse(S):
    """Inverse of the (B, m, m) innovation covariances: by cofactors for m <= 3 (a compiled
    loop; LAPACK's per-call overhead is most of the cost there), by LAPACK beyond. A
    singular S gives non-finite elements (its NIS is then not finite: not accepted)."""
    if S.shape[-1] > 3:
        return np.linalg.inv(S)
    out = np.empty(S.shape)
    _inverse_small(np.ascontiguousarray(S, dtype=float), out)
    return out


@njit(cache=True, error_model="numpy")
def _inverse_small(S, out):
    """out[b] = S[b]^-1 for (B, m, m) matrices, m = 1, 2 or 3, by cofactors over the
    determinant (a singular S[b] gives infinities or NaN); the inverse of S's units."""
    m = S.shape[-1]
    for b in range(S.shape[0]):
        A = S[b]
        if m == 1:
            out[b, 0, 0] = 1.0 / A[0, 0]
        elif m == 2:
            inv_det = 1.0 / (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0])
            out[b, 0, 0] = A[1, 1] * inv_det
            out[b, 0, 1] = -A[0, 1] * inv_det
            out[b, 1, 0] = -A[1, 0] * inv_det
            out[b, 1, 1] = A[0, 0] * inv_det
        else:
            c00 = A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]
            c01 = A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2]
            c02 = A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]
            inv_det = 1.0 / (A[0, 0] * c00 + A[0, 1] * c01 + A[0, 2] * c02)
            out[b, 0, 0] = c00 * inv_det
            out[b, 1, 0] = c01 * inv_det
            out[b, 2, 0] = c02 * inv_det
            out[b, 0, 1] = (A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2]) * inv_det
            out[b, 1, 1] = (A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0]) * inv_det
            out[b, 2, 1] = (A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1]) * inv_det
            out[b, 0, 2] = (A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1]) * inv_det
            out[b, 1, 2] = (A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2]) * inv_det
            out[b, 2, 2] = (A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]) * inv_det


def guard_covariance(P, rel_floor=1e-9):
    """Realizations of a symmetric P with a non-positive or non-finite diagonal get their
    eigenvalues lifted to ``rel_floor`` times the largest one (in place)."""
    d = np.diagonal(P, axis1=-2, axis2=-1)
    ok = (d > 0.0) & (d < np.inf)                  # positive and finite (NaN is neither)
    if ok.all():
        return P
    bad = ~ok.all(axis=-1)
    if bad.any():
        w, V = np.linalg.eigh(np.nan_to_num(P[bad]))
        floor = rel_floor * np.maximum(w.max(axis=-1, keepdims=True), 1e-30)
        P[bad] = (V * np.maximum(w, floor)[..., None, :]) @ np.swapaxes(V, -1, -2)
    return P
