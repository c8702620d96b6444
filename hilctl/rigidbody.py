"""Rigid-body dynamics of a serial chain of revolute joints, compiled: RNEA, CRBA and ABA (the ABA
derivatives: hilctl.rigidbody_derivatives), on data read once from a Pinocchio model.

Pinocchio's own algorithms are the reference (tests/test_rigidbody.py holds these to them on random
states); these exist because a call into Pinocchio from Python costs a microsecond or more of dispatch,
while a compiled caller (the simulated arm's RK4 step, the EKF-ESO's update) can call these for the cost
of the arithmetic. Only what they can do is accepted: every joint revolute (about x, y, z or any fixed
axis), each the child of the one before, one coordinate each. `SerialChain.of` refuses anything else
with `UnsupportedModel`, and the caller keeps Pinocchio for that model.

Conventions (Featherstone's, in Pinocchio's ordering): spatial vectors are (linear, angular) in the
link's own frame at the joint's origin. Link i's data row (`links[i]`) holds its joint placement in the
parent's frame (R0 row-major, p0), the joint's axis u, the 6×6 spatial inertia at the joint's origin
and the joint's armature. Motion from the parent's frame to link i's is X_i = [[E, −E·p̂], [0, E]]
with E = (R0·Rot(u, q_i))ᵀ; force goes back with X_iᵀ. Gravity enters as the base's acceleration −g.
"""

from __future__ import annotations

import numpy as np

from hilctl.jit import kernel

# Offsets into a link's row: the placement, the axis, the spatial inertia (6×6, row-major), the
# armature, and the inertia's parts (mass, centre of mass, rotational inertia about it, row-major).
R0, P0, AXIS, INERTIA, ARMATURE, MASS, COM, ICOM, ROW = 0, 9, 12, 15, 51, 52, 53, 56, 65


class UnsupportedModel(ValueError):
    """The model is not a serial chain of revolute joints: use Pinocchio's algorithms for it."""


class SerialChain:
    """A Pinocchio model's serial revolute chain as two arrays the kernels take: `links` (n, ROW) and
    `base_acc` (6,), the base's spatial acceleration −g (or zero, `weightless`)."""

    def __init__(self, links: np.ndarray, base_acc: np.ndarray):
        self.links, self.base_acc = links, base_acc
        self.n = links.shape[0]

    @classmethod
    def of(cls, model) -> SerialChain:
        """Read once from a pinocchio.Model; UnsupportedModel if it is not a serial revolute chain."""
        n = model.njoints - 1
        if n < 1 or model.nq != n or model.nv != n:
            raise UnsupportedModel(f"the model has {n} joints, nq = {model.nq}, nv = {model.nv}: not one "
                                   "coordinate a joint")
        links = np.zeros((n, ROW))
        for i in range(1, n + 1):
            joint = model.joints[i]
            kind = joint.shortname()
            if model.parents[i] != i - 1:
                raise UnsupportedModel(f"joint {model.names[i]!r} hangs from joint {model.parents[i]}, not from "
                                       f"the one before it: a branched tree, not a serial chain")
            if joint.idx_q != i - 1 or joint.idx_v != i - 1:
                raise UnsupportedModel(f"joint {model.names[i]!r}: coordinates out of order")
            if kind in ("JointModelRX", "JointModelRY", "JointModelRZ"):
                axis = np.eye(3)["XYZ".index(kind[-1])]
            elif kind == "JointModelRevoluteUnaligned":
                axis = np.asarray(joint.extract().axis, float)
            else:
                raise UnsupportedModel(f"joint {model.names[i]!r} is a {kind}: only revolute joints are compiled")
            placement = model.jointPlacements[i]
            inertia = model.inertias[i]
            m, c = float(inertia.mass), np.asarray(inertia.lever, float)
            chat = _hat(c)
            spatial = np.zeros((6, 6))
            spatial[:3, :3] = m * np.eye(3)
            spatial[:3, 3:] = -m * chat
            spatial[3:, :3] = m * chat
            spatial[3:, 3:] = np.asarray(inertia.inertia, float) - m * chat @ chat
            row = links[i - 1]
            row[R0:P0] = np.asarray(placement.rotation, float).ravel()
            row[P0:AXIS] = np.asarray(placement.translation, float)
            row[AXIS:INERTIA] = axis
            row[INERTIA:ARMATURE] = spatial.ravel()
            row[ARMATURE] = float(model.armature[i - 1])
            row[MASS], row[COM:ICOM] = m, c
            row[ICOM:ROW] = np.asarray(inertia.inertia, float).ravel()
        base_acc = np.zeros(6)
        base_acc[:3] = -np.asarray(model.gravity.linear, float)
        base_acc[3:] = -np.asarray(model.gravity.angular, float)
        return cls(links, base_acc)

    def weightless(self) -> SerialChain:
        """The same chain without gravity: rnea(q, 0, x) is then M(q)·x."""
        return SerialChain(self.links, np.zeros(6))


def _hat(c: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])


@kernel
def rotation(links, i, qi, R):
    """R (3×3) = R0·Rot(u, qi): link i's orientation in its parent's frame."""
    row = links[i]
    ux, uy, uz = row[AXIS], row[AXIS + 1], row[AXIS + 2]
    c, s = np.cos(qi), np.sin(qi)
    t = 1.0 - c
    r00, r01, r02 = c + t * ux * ux, t * ux * uy - s * uz, t * ux * uz + s * uy
    r10, r11, r12 = t * uy * ux + s * uz, c + t * uy * uy, t * uy * uz - s * ux
    r20, r21, r22 = t * uz * ux - s * uy, t * uz * uy + s * ux, c + t * uz * uz
    for a in range(3):
        b0, b1, b2 = row[R0 + 3 * a], row[R0 + 3 * a + 1], row[R0 + 3 * a + 2]
        R[a, 0] = b0 * r00 + b1 * r10 + b2 * r20
        R[a, 1] = b0 * r01 + b1 * r11 + b2 * r21
        R[a, 2] = b0 * r02 + b1 * r12 + b2 * r22


@kernel
def _transform(links, i, qi, X):
    """X (6×6) = the motion transform from link i's parent's frame to link i's at joint angle qi."""
    row = links[i]
    R = np.empty((3, 3))
    rotation(links, i, qi, R)
    px, py, pz = row[P0], row[P0 + 1], row[P0 + 2]
    for a in range(6):
        for b in range(6):
            X[a, b] = 0.0
    for a in range(3):
        for b in range(3):
            X[a, b] = X[3 + a, 3 + b] = R[b, a]  # E = Rᵀ
    # upper right: −E·p̂, p̂ = [[0, −pz, py], [pz, 0, −px], [−py, px, 0]]
    for a in range(3):
        e0, e1, e2 = X[a, 0], X[a, 1], X[a, 2]
        X[a, 3] = -(e1 * pz - e2 * py)
        X[a, 4] = -(-e0 * pz + e2 * px)
        X[a, 5] = -(e0 * py - e1 * px)


@kernel
def forward_kinematics(links, q, Xs):
    for i in range(links.shape[0]):
        _transform(links, i, q[i], Xs[i])


@kernel
def same_kinematics(links, other):
    """Whether two chains have the same joint placements and axes (so the same transforms at any q)."""
    if links.shape[0] != other.shape[0]:
        return False
    for i in range(links.shape[0]):
        for c in range(INERTIA):
            if links[i, c] != other[i, c]:
                return False
    return True


@kernel
def crm(v, m, out):
    """out = v × m (motion cross motion), (linear, angular)."""
    out[0] = v[4] * m[2] - v[5] * m[1] + v[1] * m[5] - v[2] * m[4]
    out[1] = v[5] * m[0] - v[3] * m[2] + v[2] * m[3] - v[0] * m[5]
    out[2] = v[3] * m[1] - v[4] * m[0] + v[0] * m[4] - v[1] * m[3]
    out[3] = v[4] * m[5] - v[5] * m[4]
    out[4] = v[5] * m[3] - v[3] * m[5]
    out[5] = v[3] * m[4] - v[4] * m[3]


@kernel
def crf(v, f, out):
    """out = v ×* f (motion cross force), (linear, angular)."""
    out[0] = v[4] * f[2] - v[5] * f[1]
    out[1] = v[5] * f[0] - v[3] * f[2]
    out[2] = v[3] * f[1] - v[4] * f[0]
    out[3] = v[4] * f[5] - v[5] * f[4] + v[1] * f[2] - v[2] * f[1]
    out[4] = v[5] * f[3] - v[3] * f[5] + v[2] * f[0] - v[0] * f[2]
    out[5] = v[3] * f[4] - v[4] * f[3] + v[0] * f[1] - v[1] * f[0]


@kernel
def rnea(links, base_acc, q, v, a, tau):
    """tau = M(q)·a + C(q, v)·v + g(q) (+ armature·a), Pinocchio's pin.rnea."""
    n = links.shape[0]
    Xs = np.empty((n, 6, 6))
    forward_kinematics(links, q, Xs)
    rnea_at(links, base_acc, Xs, v, a, tau)


@kernel
def rnea_at(links, base_acc, Xs, v, a, tau):
    n = links.shape[0]
    vel = np.zeros(6)
    acc = base_acc.copy()
    f = np.empty((n, 6))
    nv = np.empty(6)
    na = np.empty(6)
    tmp = np.empty(6)
    h = np.empty(6)
    for i in range(n):
        X, row = Xs[i], links[i]
        for r in range(6):
            sv = 0.0
            sa = 0.0
            for c in range(6):
                sv += X[r, c] * vel[c]
                sa += X[r, c] * acc[c]
            nv[r], na[r] = sv, sa
        for r in range(3):
            u = row[AXIS + r]
            nv[3 + r] += u * v[i]
            na[3 + r] += u * a[i]
        # + v_i × S·q̇_i, S·q̇_i = (0, u·q̇_i)
        for r in range(3):
            tmp[r] = 0.0
            tmp[3 + r] = row[AXIS + r] * v[i]
        crm(nv, tmp, h)
        for r in range(6):
            na[r] += h[r]
            vel[r], acc[r] = nv[r], na[r]
        # f_i = I·a_i + v_i ×* (I·v_i)
        for r in range(6):
            sv = 0.0
            sa = 0.0
            for c in range(6):
                inertia = row[INERTIA + 6 * r + c]
                sv += inertia * vel[c]
                sa += inertia * acc[c]
            h[r], f[i, r] = sv, sa
        crf(vel, h, tmp)
        for r in range(6):
            f[i, r] += tmp[r]
    for i in range(n - 1, -1, -1):
        row = links[i]
        tau[i] = row[AXIS] * f[i, 3] + row[AXIS + 1] * f[i, 4] + row[AXIS + 2] * f[i, 5] + row[ARMATURE] * a[i]
        if i > 0:
            X = Xs[i]
            for c in range(6):
                s = 0.0
                for r in range(6):
                    s += X[r, c] * f[i, r]
                f[i - 1, c] += s


@kernel
def crba(links, q, M):
    """M(q), the joint-space inertia matrix (armature on its diagonal), whole and symmetric."""
    n = links.shape[0]
    Xs = np.empty((n, 6, 6))
    forward_kinematics(links, q, Xs)
    crba_at(links, Xs, M)


@kernel
def crba_at(links, Xs, M):
    n = links.shape[0]
    Ic = np.empty((n, 6, 6))
    for i in range(n):
        for r in range(6):
            for c in range(6):
                Ic[i, r, c] = links[i, INERTIA + 6 * r + c]
    tmp = np.empty((6, 6))
    for i in range(n - 1, 0, -1):  # Ic_λ += X_iᵀ·Ic_i·X_i
        X = Xs[i]
        for r in range(6):
            for c in range(6):
                s = 0.0
                for k in range(6):
                    s += Ic[i, r, k] * X[k, c]
                tmp[r, c] = s
        for r in range(6):
            for c in range(6):
                s = 0.0
                for k in range(6):
                    s += X[k, r] * tmp[k, c]
                Ic[i - 1, r, c] += s
    F = np.empty(6)
    G = np.empty(6)
    for i in range(n):
        row = links[i]
        for r in range(6):  # F = Ic_i·S_i, S_i = (0, u)
            F[r] = Ic[i, r, 3] * row[AXIS] + Ic[i, r, 4] * row[AXIS + 1] + Ic[i, r, 5] * row[AXIS + 2]
        M[i, i] = row[AXIS] * F[3] + row[AXIS + 1] * F[4] + row[AXIS + 2] * F[5] + row[ARMATURE]
        for j in range(i, 0, -1):  # walk F up to each ancestor λ = j − 1
            X = Xs[j]
            for c in range(6):
                s = 0.0
                for r in range(6):
                    s += X[r, c] * F[r]
                G[c] = s
            for c in range(6):
                F[c] = G[c]
            up = links[j - 1]
            mij = up[AXIS] * F[3] + up[AXIS + 1] * F[4] + up[AXIS + 2] * F[5]
            M[i, j - 1] = mij
            M[j - 1, i] = mij


@kernel
def aba(links, base_acc, q, v, tau, qdd):
    """qdd = M(q)⁻¹·(tau − C(q, v)·v − g(q)), Featherstone's articulated-body algorithm (pin.aba)."""
    n = links.shape[0]
    Xs = np.empty((n, 6, 6))
    ws = aba_workspace(n)
    forward_kinematics(links, q, Xs)
    aba_at(links, base_acc, Xs, v, tau, qdd, ws, True)


# A link's row of the ABA's workspace: its velocity, bias acceleration c = v × S·q̇, articulated inertia,
# bias force, U = IA·S, D, u, 1/D, (IA − U·Uᵀ/D)·c and the bias force v ×* I·v it starts from; rows n and
# n + 1 are scratch (IA − U·Uᵀ/D, Ia·X, pa, a 6-vector).
W_VEL, W_BIAS, W_IA, W_PA, W_U, W_D, W_UU, W_INV, W_IAC, W_PA0, W_ROW = 0, 6, 12, 48, 54, 60, 61, 62, 63, 69, 75


@kernel
def aba_workspace(n):
    """Scratch for `aba_at` (n + 2, W_ROW): allocated once by a caller that runs the ABA many times."""
    return np.empty((n + 2, W_ROW))


@kernel
def aba_at(links, base_acc, Xs, v, tau, qdd, ws, articulate):
    """The ABA on transforms already computed (`forward_kinematics`), in two parts: the velocities,
    bias terms and articulated inertias, which depend on (q, q̇) alone, then the bias forces under τ and
    q̈. articulate=False skips the first and takes ws as a call at the same (q, q̇) left it: a second
    torque at the same instant costs the second part only, with the same result to the bit.

    X = [[E, −E·p̂], [0, E]]: its lower-left block is zero, which the products below skip (X·x: rows 0–2
    need all six columns, rows 3–5 only columns 3–5)."""
    n = links.shape[0]
    if articulate:
        Ia = ws[n, 0:36]
        h = ws[n, 42:48]
        tmp = ws[n, 48:54]
        T = ws[n + 1, 0:36]
        for i in range(n):
            X, row, w = Xs[i], links[i], ws[i]
            for r in range(6):
                s = 0.0
                if i > 0:
                    prev = ws[i - 1]
                    for c in range(0 if r < 3 else 3, 6):
                        s += X[r, c] * prev[W_VEL + c]
                w[W_VEL + r] = s
            for r in range(3):
                w[W_VEL + 3 + r] += row[AXIS + r] * v[i]
                tmp[r] = 0.0
                tmp[3 + r] = row[AXIS + r] * v[i]
            crm(w[W_VEL:W_VEL + 6], tmp, w[W_BIAS:W_BIAS + 6])
            for r in range(6):
                s = 0.0
                for c in range(6):
                    inertia = row[INERTIA + 6 * r + c]
                    w[W_IA + 6 * r + c] = inertia
                    s += inertia * w[W_VEL + c]
                h[r] = s
            crf(w[W_VEL:W_VEL + 6], h, w[W_PA0:W_PA0 + 6])
        for i in range(n - 1, -1, -1):
            row, w = links[i], ws[i]
            ux, uy, uz = row[AXIS], row[AXIS + 1], row[AXIS + 2]
            for r in range(6):
                w[W_U + r] = w[W_IA + 6 * r + 3] * ux + w[W_IA + 6 * r + 4] * uy + w[W_IA + 6 * r + 5] * uz
            d = ux * w[W_U + 3] + uy * w[W_U + 4] + uz * w[W_U + 5] + row[ARMATURE]
            w[W_D] = d
            if i > 0:
                inv = 1.0 / d
                w[W_INV] = inv
                for r in range(6):
                    for c in range(6):
                        Ia[6 * r + c] = w[W_IA + 6 * r + c] - w[W_U + r] * w[W_U + c] * inv
                for r in range(6):
                    s = 0.0
                    for c in range(6):
                        s += Ia[6 * r + c] * w[W_BIAS + c]
                    w[W_IAC + r] = s
                X, up = Xs[i], ws[i - 1]
                # T = Ia·X (X[k, c] = 0 for k ≥ 3, c < 3), then the upper triangle of Xᵀ·T, mirrored.
                for r in range(6):
                    for c in range(6):
                        s = 0.0
                        for k in range(3 if c < 3 else 6):
                            s += Ia[6 * r + k] * X[k, c]
                        T[6 * r + c] = s
                for r in range(6):
                    for c in range(r, 6):
                        s = 0.0
                        for k in range(3 if r < 3 else 6):
                            s += X[k, r] * T[6 * k + c]
                        up[W_IA + 6 * r + c] += s
                        if c != r:
                            up[W_IA + 6 * c + r] += s
    pa = ws[n, 36:42]
    h = ws[n, 42:48]
    tmp = ws[n, 48:54]
    for i in range(n):
        w = ws[i]
        for r in range(6):
            w[W_PA + r] = w[W_PA0 + r]
    for i in range(n - 1, -1, -1):
        row, w = links[i], ws[i]
        w[W_UU] = tau[i] - (row[AXIS] * w[W_PA + 3] + row[AXIS + 1] * w[W_PA + 4] + row[AXIS + 2] * w[W_PA + 5])
        if i > 0:
            inv = w[W_INV]
            ui = w[W_UU]
            for r in range(6):
                pa[r] = w[W_PA + r] + w[W_IAC + r] + w[W_U + r] * ui * inv
            X, up = Xs[i], ws[i - 1]
            for r in range(6):
                s = 0.0
                for k in range(3 if r < 3 else 6):
                    s += X[k, r] * pa[k]
                up[W_PA + r] += s
    for r in range(6):
        h[r] = base_acc[r]
    for i in range(n):
        X, row, w = Xs[i], links[i], ws[i]
        for r in range(6):
            s = w[W_BIAS + r]
            for c in range(0 if r < 3 else 3, 6):
                s += X[r, c] * h[c]
            tmp[r] = s
        s = 0.0
        for r in range(6):
            s += w[W_U + r] * tmp[r]
        qdd[i] = (w[W_UU] - s) / w[W_D]
        for r in range(3):
            tmp[3 + r] += row[AXIS + r] * qdd[i]
        for r in range(6):
            h[r] = tmp[r]
