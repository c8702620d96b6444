"""The ABA derivatives of a serial revolute chain (hilctl.rigidbody's data), compiled: what the EKF-ESO
needs each cycle, ∂q̈/∂q and ∂q̈/∂q̇ of the nominal forward dynamics, with q̈ and M⁻¹.

Held to pin.computeABADerivatives by tests/test_rigidbody.py. Four passes (`forward`, `backward`,
`solve`, `brackets`) over shared buffers, rather than one function: Numba's compile time grows faster
than a function's size.
"""

from __future__ import annotations

import numpy as np

from hilctl.jit import kernel
from hilctl.rigidbody import ARMATURE, AXIS, COM, ICOM, MASS, P0, crf, crm, rotation


@kernel
def aba_derivatives(links, base_acc, q, v, tau, qdd, dqdd_dq, dqdd_dv, minv):
    """qdd = M(q)⁻¹·(τ − C(q, v)·v − g(q)) and its derivatives ∂q̈/∂q, ∂q̈/∂v, with M(q)⁻¹ (= ∂q̈/∂τ) in
    minv: what pin.computeABADerivatives leaves in data.ddq, ddq_dq, ddq_dv and Minv.

    One pass in the world frame gives M, the bias τ at q̈ = 0, then q̈ by Cholesky (the ABA's q̈ to
    rounding) and, at that q̈, ∂τ/∂q and ∂τ/∂v of the RNEA; since τ = RNEA(q, v, q̈(q, v, τ)),
    ∂q̈/∂q = −M⁻¹·∂RNEA/∂q and ∂q̈/∂v = −M⁻¹·∂RNEA/∂v.

    Every link k ≥ j turns rigidly about joint j's axis S_j when q_j moves, so a world-frame quantity
    of such a link changes by S_j × (a motion) or S_j ×* (a force). What is not rigid is what the links
    before j contribute: with w_j = S_j × v_{j−1} and β_j = S_j × a_{j−1} − w_j × v_{j−1},

        ∂v_k/∂q_j = S_j × v_k − w_j,   ∂a_k/∂q_j = S_j × a_k − β_j − w_j × v_k,
        ∂v_k/∂q̇_j = S_j,              ∂a_k/∂q̇_j = S_j × v_k − 2·w_j              (k ≥ j).

    Through f_k = I_k·a_k + v_k ×* I_k·v_k and τ_i = S_iᵀ·Σ_{k≥i} f_k (the rigid parts cancel against
    ∂S_i/∂q_j = S_j × S_i), with the composites over k ≥ i of I_k (IC), D_k = I_k·(v_k×) − (v_k×*)·I_k
    (DC, symmetric), I_k·v_k (hC) and f_k (F):

        i ≥ j:  ∂τ_i/∂q_j = S_iᵀ·[−IC_i·β_j + DC_i·w_j − w_j ×* hC_i]
                ∂τ_i/∂q̇_j = S_iᵀ·[−DC_i·S_j − 2·IC_i·w_j + S_j ×* hC_i]
        i < j:  the same brackets at j, plus S_j ×* F_j in ∂τ_i/∂q_j,

    and M_ij = S_iᵀ·IC_max(i,j)·S_j (+ armature on the diagonal)."""
    n = links.shape[0]
    # Split in four kernels: Numba's compile time grows faster than the size of a function.
    # (hilctl.observers.ekf_eso_update calls the four itself, with the same buffers.)
    mats = np.empty((4, n + 1, 6, 6))
    vecs = np.empty((13, n + 1, 6))
    nn = np.empty((3, n, n))
    M, dq, dv = nn[0], nn[1], nn[2]
    b = np.empty(n)
    args = (links, base_acc, q, v, tau, qdd, dqdd_dq, dqdd_dv, minv, mats, vecs, M, b, dq, dv)
    forward(*args)
    backward(*args)
    solve(*args)
    brackets(*args)


@kernel
def forward(links, base_acc, q, v, tau, qdd, dqdd_dq, dqdd_dv, minv, mats, vecs, M, b, dq, dv):
    """Pass 1: world placements, S, inertias, velocities, accelerations at q̈ = 0."""
    n = links.shape[0]
    Iw = mats[0]
    S = vecs[0]
    vel = vecs[1]
    acc = vecs[2]
    w = vecs[3]
    tmp = vecs[12, 0]
    Rw = mats[3, :n, :3, :3]  # link i's world rotation
    Rl = mats[3, n, :3, :3]  # scratch: 3×3 blocks of mats[3, n]
    Ic = mats[3, n, 3:, :3]
    pw = mats[2, n, 0, :3]  # the current link's world position (DC[n] is scratch)
    cw = mats[2, n, 1, :3]
    for r in range(3):
        pw[r] = 0.0
    for r in range(6):
        vel[0, r] = 0.0
        acc[0, r] = base_acc[r]  # the accelerations at q̈ = 0 first
    for i in range(n):
        row = links[i]
        rotation(links, i, q[i], Rl)
        for r in range(3):
            s = pw[r]
            for k in range(3):
                s += (Rw[i - 1, r, k] if i > 0 else (1.0 if r == k else 0.0)) * row[P0 + k]
            cw[r] = s
        for r in range(3):
            pw[r] = cw[r]
            for c in range(3):
                if i == 0:
                    Rw[i, r, c] = Rl[r, c]
                else:
                    s = 0.0
                    for k in range(3):
                        s += Rw[i - 1, r, k] * Rl[k, c]
                    Rw[i, r, c] = s
        Ri = Rw[i]
        # S_i = (p × ω, ω), ω = R·u
        for r in range(3):
            S[i, 3 + r] = Ri[r, 0] * row[AXIS] + Ri[r, 1] * row[AXIS + 1] + Ri[r, 2] * row[AXIS + 2]
        px, py, pz = pw[0], pw[1], pw[2]
        S[i, 0] = py * S[i, 5] - pz * S[i, 4]
        S[i, 1] = pz * S[i, 3] - px * S[i, 5]
        S[i, 2] = px * S[i, 4] - py * S[i, 3]
        # world inertia: mass m at c_w = p + R·c, rotational inertia R·Ic·Rᵀ about it
        m = row[MASS]
        for r in range(3):
            s = pw[r]
            for k in range(3):
                s += Ri[r, k] * row[COM + k]
            cw[r] = s
        for r in range(3):
            for c in range(3):
                s = 0.0
                for k in range(3):
                    s += Ri[r, k] * row[ICOM + 3 * k + c]
                Rl[r, c] = s  # R·Ic
        for r in range(3):
            for c in range(3):
                s = 0.0
                for k in range(3):
                    s += Rl[r, k] * Ri[c, k]
                Ic[r, c] = s
        cx, cy, cz = cw[0], cw[1], cw[2]
        Ik = Iw[i]
        for r in range(6):
            for c in range(6):
                Ik[r, c] = 0.0
        Ik[0, 0] = Ik[1, 1] = Ik[2, 2] = m
        Ik[3, 1], Ik[3, 2], Ik[4, 0], Ik[4, 2], Ik[5, 0], Ik[5, 1] = -m * cz, m * cy, m * cz, -m * cx, -m * cy, m * cx
        Ik[1, 3], Ik[2, 3], Ik[0, 4], Ik[2, 4], Ik[0, 5], Ik[1, 5] = -m * cz, m * cy, m * cz, -m * cx, -m * cy, m * cx
        cc = cx * cx + cy * cy + cz * cz  # Ic − m·ĉ·ĉ = Ic + m·(|c|²·1 − c·cᵀ)
        for r in range(3):
            for c in range(3):
                Ik[3 + r, 3 + c] = Ic[r, c] + m * ((cc if r == c else 0.0) - cw[r] * cw[c])
        for r in range(6):
            vel[i + 1, r] = vel[i, r] + S[i, r] * v[i]
        crm(S[i], vel[i], w[i])
        crm(vel[i + 1], S[i], tmp)
        for r in range(6):
            acc[i + 1, r] = acc[i, r] + tmp[r] * v[i]


@kernel
def backward(links, base_acc, q, v, tau, qdd, dqdd_dq, dqdd_dv, minv, mats, vecs, M, b, dq, dv):
    """Pass 2: the composites IC, DC, hC and the forces F at q̈ = 0."""
    n = links.shape[0]
    Iw = mats[0]
    IC = mats[1]
    DC = mats[2]
    vel = vecs[1]
    acc = vecs[2]
    hC = vecs[5]
    F = vecs[6]
    tmp = vecs[12, 0]
    tmp2 = vecs[12, 1]
    h = vecs[12, 2]
    wh = mats[3, n, :3, 3:]
    nh = mats[3, n, 3:, 3:]
    G = mats[1, n]  # scratch (IC[n]) until the composites use it
    # Backward: the composites, and the forces at q̈ = 0
    for r in range(6):
        hC[n, r] = 0.0
        F[n, r] = 0.0
    for i in range(n - 1, -1, -1):
        Ik, vi = Iw[i], vel[i + 1]
        for r in range(6):
            s = 0.0
            t = 0.0
            for c in range(6):
                s += Ik[r, c] * vi[c]
                t += Ik[r, c] * acc[i + 1, c]
            h[r], tmp[r] = s, t
        crf(vi, h, tmp2)
        for r in range(6):
            hC[i, r] = hC[i + 1, r] + h[r]
            F[i, r] = F[i + 1, r] + tmp[r] + tmp2[r]
        # D_i = I·(v×) − (v×*)·I = G + Gᵀ with G = I·(v×), since (v×*) = −(v×)ᵀ and I is symmetric;
        # (v×) = [[ω̂, ν̂], [0, ω̂]].
        _hat3(vi[3], vi[4], vi[5], wh)
        _hat3(vi[0], vi[1], vi[2], nh)
        for r in range(6):
            for c in range(3):
                s = 0.0
                t = 0.0
                for k in range(3):
                    s += Ik[r, k] * wh[k, c]
                    t += Ik[r, k] * nh[k, c] + Ik[r, 3 + k] * wh[k, c]
                G[r, c], G[r, 3 + c] = s, t
        for r in range(6):
            for c in range(6):
                if i == n - 1:
                    IC[i, r, c] = Ik[r, c]
                    DC[i, r, c] = G[r, c] + G[c, r]
                else:
                    IC[i, r, c] = IC[i + 1, r, c] + Ik[r, c]
                    DC[i, r, c] = DC[i + 1, r, c] + G[r, c] + G[c, r]


@kernel
def solve(links, base_acc, q, v, tau, qdd, dqdd_dq, dqdd_dv, minv, mats, vecs, M, b, dq, dv):
    """Pass 3: M, q̈ = M⁻¹·(τ − b), then the accelerations and forces at q̈, β."""
    n = links.shape[0]
    Iw = mats[0]
    IC = mats[1]
    DC = mats[2]
    S = vecs[0]
    vel = vecs[1]
    acc = vecs[2]
    w = vecs[3]
    beta = vecs[4]
    F = vecs[6]
    rI = vecs[7]
    rD = vecs[8]
    tmp = vecs[12, 0]
    tmp2 = vecs[12, 1]
    h = vecs[12, 2]
    # M, the bias b_i = S_i·F_i (q̈ = 0), q̈ = M⁻¹·(τ − b)
    for i in range(n):
        for r in range(6):
            s = 0.0
            t = 0.0
            for k in range(6):
                s += IC[i, r, k] * S[i, k]
                t += DC[i, r, k] * S[i, k]  # DC is symmetric
            rI[i, r], rD[i, r] = s, t
    for i in range(n):
        for j in range(i + 1):
            s = 0.0
            for k in range(6):
                s += rI[i, k] * S[j, k]
            M[i, j] = s
            M[j, i] = s
        M[i, i] += links[i, ARMATURE]
        s = 0.0
        for k in range(6):
            s += S[i, k] * F[i, k]
        b[i] = tau[i] - s
    _inverse_spd(M, minv)
    for i in range(n):
        s = 0.0
        for k in range(n):
            s += minv[i, k] * b[k]
        qdd[i] = s
    # At q̈: a_i += Σ_{l≤i} S_l·q̈_l (tmp), F_i += Σ_{k≥i} I_k·Δa_k
    for r in range(6):
        tmp[r] = 0.0
    for i in range(n):
        for r in range(6):
            tmp[r] += S[i, r] * qdd[i]
            acc[i + 1, r] += tmp[r]
        for r in range(6):
            s = 0.0
            for c in range(6):
                s += Iw[i, r, c] * tmp[c]
            h[r] = s
        for k in range(i + 1):
            for r in range(6):
                F[k, r] += h[r]
    for i in range(n):
        crm(S[i], acc[i], tmp)
        crm(w[i], vel[i], tmp2)
        for r in range(6):
            beta[i, r] = tmp[r] - tmp2[r]


@kernel
def brackets(links, base_acc, q, v, tau, qdd, dqdd_dq, dqdd_dv, minv, mats, vecs, M, b, dq, dv):
    """Pass 4: ∂τ/∂q, ∂τ/∂v, then ∂q̈/∂q = −M⁻¹·∂τ/∂q, ∂q̈/∂v = −M⁻¹·∂τ/∂v."""
    n = links.shape[0]
    IC = mats[1]
    DC = mats[2]
    S = vecs[0]
    w = vecs[3]
    beta = vecs[4]
    hC = vecs[5]
    F = vecs[6]
    rI = vecs[7]
    rD = vecs[8]
    sh = vecs[9]
    P = vecs[10]
    Q = vecs[11]
    tmp = vecs[12, 0]
    tmp2 = vecs[12, 1]
    # Per link i: rI = IC_i·S_i, rD = DC_i·S_i (above), sh = S_i ×* hC_i; per joint j: the brackets at j.
    for i in range(n):
        crf(S[i], hC[i], sh[i])
        crf(S[i], F[i], tmp)
        crf(w[i], hC[i], tmp2)
        for r in range(6):
            p = tmp[r] - tmp2[r]
            qq = sh[i, r]
            for k in range(6):
                p += -IC[i, r, k] * beta[i, k] + DC[i, r, k] * w[i, k]
                qq += -DC[i, r, k] * S[i, k] - 2.0 * IC[i, r, k] * w[i, k]
            P[i, r], Q[i, r] = p, qq
    for i in range(n):
        for j in range(n):
            s = 0.0
            t = 0.0
            if j <= i:
                for k in range(6):
                    s += -rI[i, k] * beta[j, k] + (rD[i, k] + sh[i, k]) * w[j, k]
                    t += -(rD[i, k] + sh[i, k]) * S[j, k] - 2.0 * rI[i, k] * w[j, k]
            else:
                for k in range(6):
                    s += S[i, k] * P[j, k]
                    t += S[i, k] * Q[j, k]
            dq[i, j], dv[i, j] = s, t
    for r in range(n):
        for c in range(n):
            s = 0.0
            t = 0.0
            for k in range(n):
                s -= minv[r, k] * dq[k, c]
                t -= minv[r, k] * dv[k, c]
            dqdd_dq[r, c], dqdd_dv[r, c] = s, t


@kernel
def _hat3(x, y, z, out):
    out[0, 0], out[0, 1], out[0, 2] = 0.0, -z, y
    out[1, 0], out[1, 1], out[1, 2] = z, 0.0, -x
    out[2, 0], out[2, 1], out[2, 2] = -y, x, 0.0


@kernel
def _inverse_spd(M, out):
    """out = M⁻¹ for a symmetric positive-definite M, by Cholesky."""
    n = M.shape[0]
    L = np.zeros((n, n))
    cholesky(M, 0.0, L)
    for i in range(n):
        for c in range(n):
            out[i, c] = 1.0 if i == c else 0.0
    cholesky_solve(L, out)


@kernel
def cholesky(A, shift, L):
    """L (n×n, lower) with L·Lᵀ = A[:n, :n] + shift·I, n = L's size (A may be larger)."""
    n = L.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j] + shift if i == j else A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = np.sqrt(s) if i == j else s / L[j, j]


@kernel
def cholesky_solve(L, X):
    """X ← (L·Lᵀ)⁻¹·X in place, every column at once: a row at a time, as updates along contiguous rows,
    rather than one forward and one back substitution per column (each a chain of divisions)."""
    n, m = L.shape[0], X.shape[1]
    for i in range(n):  # forward: L·Z = X
        for k in range(i):
            f = L[i, k]
            for c in range(m):
                X[i, c] -= f * X[k, c]
        for c in range(m):
            X[i, c] /= L[i, i]
    for i in range(n - 1, -1, -1):  # back: Lᵀ·X = Z
        for k in range(i + 1, n):
            f = L[k, i]
            for c in range(m):
                X[i, c] -= f * X[k, c]
        for c in range(m):
            X[i, c] /= L[i, i]
