"""Controllers: the nonsingular fast terminal sliding surface, the classic and improved reaching laws,
the paper's NFTSMC family, and a computed-torque PD baseline.

Sign convention: e = q_d − q̂, ė = q̇_d − q̂̇. Every law ends in one nominal inverse-dynamics call,
τ = RNEA0(q̂, q̂̇, q̈_cmd), which equals M0(q̂)·q̈_cmd + n0(q̂, q̂̇) without forming M0.
Every controller compensates the observer's disturbance estimate â (zero when there is no observer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hilctl import rigidbody
from hilctl.jit import kernel


def sig(x: np.ndarray, r: float) -> np.ndarray:
    """sig(x)^r = |x|^r·sign(x)."""
    return np.abs(x) ** r * np.sign(x)


def sat(x: np.ndarray) -> np.ndarray:
    """Unit saturation: x inside [−1, 1], ±1 outside."""
    return np.clip(x, -1.0, 1.0)


@dataclass(frozen=True)
class Surface:
    """s = e + p1·sig(e)^r1 + p2·sig(ė)^r2 + p3·ė, nonsingular for r1 > r2 > 1, r2 < 2, p3 > 0."""

    p1: float
    r1: float
    p2: float
    r2: float
    p3: float

    def s(self, e, ed):
        return e + self.p1 * sig(e, self.r1) + self.p2 * sig(ed, self.r2) + self.p3 * ed

    def phi(self, e):
        """∂s/∂e = 1 + p1·r1·|e|^(r1−1) (the paper's extra sign(e) is a slip)."""
        return 1.0 + self.p1 * self.r1 * np.abs(e) ** (self.r1 - 1.0)

    def psi(self, ed):
        """∂s/∂ė = p2·r2·|ė|^(r2−1) + p3 ≥ p3 > 0, so ψ⁻¹ is bounded."""
        return self.p2 * self.r2 * np.abs(ed) ** (self.r2 - 1.0) + self.p3


@dataclass(frozen=True)
class ClassicReaching:
    """ṡ = −ε·sign(s) − k·s; returns R(s) with ṡ = −R(s)."""

    epsilon: float
    k: float

    def __call__(self, s):
        return self.epsilon * np.sign(s) + self.k * s


@dataclass(frozen=True)
class ImprovedReaching:
    """The paper's law ṡ = −ε·g(s)·sat(s/Φ) − k·s with g(s) = exp(tanh(ϵ|s|)) / (η + (1−η)·exp(−|s|)):
    the switching gain grows smoothly from ε on the surface to ≈ e·ε/η far from it."""

    epsilon: float
    k: float
    gain_rate: float  # ϵ
    eta: float
    boundary: float  # Φ

    def gain(self, s):
        a = np.abs(s)
        return np.exp(np.tanh(self.gain_rate * a)) / (self.eta + (1.0 - self.eta) * np.exp(-a))

    def __call__(self, s):
        return self.epsilon * self.gain(s) * sat(s / self.boundary) + self.k * s


class Controller:
    """friction: the nominal model's joint friction (identified), compensated at the estimated velocity."""

    name = "controller"

    def __init__(self, model: pin.Model, friction=None):
        self.model = model
        self.data = model.createData()
        self.friction = friction
        # A serial revolute chain's RNEA is compiled (hilctl.rigidbody); any other model's is Pinocchio's.
        try:
            self.chain: rigidbody.SerialChain | None = rigidbody.SerialChain.of(model)
        except rigidbody.UnsupportedModel:
            self.chain = None

    def compute(self, q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(τ, e, s); s is zero for controllers without a sliding surface."""
        raise NotImplementedError

    def torque(self, q_hat, qd_hat, qdd_cmd):
        if self.chain is not None:
            tau = np.empty(self.chain.n)
            rigidbody.rnea(self.chain.links, self.chain.base_acc, q_hat, qd_hat, qdd_cmd, tau)
        else:
            tau = pin.rnea(self.model, self.data, q_hat, qd_hat, qdd_cmd)
        if self.friction is not None:
            tau = tau + self.friction.torque(qd_hat)
        return tau


class Nftsmc(Controller):
    """τ = M0(q̂)[q̈_d + ψ⁻¹∘(φ∘ė + R(s)) − â] + n0(q̂, q̂̇).

    `surface` and `reaching` state the law; `nftsmc_command` is the same arithmetic compiled, which
    tests check against them."""

    def __init__(self, model, name: str, surface: Surface, reaching, friction=None):
        super().__init__(model, friction)
        self.name, self.surface, self.reaching = name, surface, reaching
        sf = surface
        if isinstance(reaching, ImprovedReaching):
            law = (1.0, reaching.epsilon, reaching.k, reaching.gain_rate, reaching.eta, reaching.boundary)
        else:
            law = (0.0, reaching.epsilon, reaching.k, 0.0, 0.0, 0.0)
        self._gains = np.array((sf.p1, sf.r1, sf.p2, sf.r2, sf.p3) + law)

    def compute(self, q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat):
        if self.chain is not None:  # the law and its RNEA in one compiled call
            out = np.empty((4, q_d.size))
            nftsmc_torque(self.chain.links, self.chain.base_acc, q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat,
                          self._gains, out)
            e, s, _, tau = out
            if self.friction is not None:
                tau = tau + self.friction.torque(qd_hat)
            return tau, e, s
        out = np.empty((3, q_d.size))
        nftsmc_command(q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat, self._gains, out)
        e, s, qdd_cmd = out
        return self.torque(q_hat, qd_hat, qdd_cmd), e, s


@kernel
def nftsmc_command(q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat, gains, out):
    """out = (e, s, q̈_cmd) of the NFTSMC law; gains = (p1, r1, p2, r2, p3, improved, ε, k, ϵ, η, Φ)."""
    p1, r1, p2, r2, p3, improved, epsilon, k, rate, eta, boundary = gains
    for j in range(q_d.size):
        e = q_d[j] - q_hat[j]
        ed = qd_d[j] - qd_hat[j]
        ae, aed = abs(e), abs(ed)
        s = e + p1 * ae**r1 * np.sign(e) + p2 * aed**r2 * np.sign(ed) + p3 * ed
        phi = 1.0 + p1 * r1 * ae ** (r1 - 1.0)
        psi = p2 * r2 * aed ** (r2 - 1.0) + p3
        if improved:
            a = abs(s)
            gain = np.exp(np.tanh(rate * a)) / (eta + (1.0 - eta) * np.exp(-a))
            reach = epsilon * gain * min(max(s / boundary, -1.0), 1.0) + k * s
        else:
            reach = epsilon * np.sign(s) + k * s
        out[0, j], out[1, j] = e, s
        out[2, j] = qdd_d[j] + (phi * ed + reach) / psi - a_hat[j]


@kernel
def nftsmc_torque(links, base_acc, q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat, gains, out):
    """out = (e, s, q̈_cmd, τ): `nftsmc_command`, then τ = RNEA0(q̂, q̂̇, q̈_cmd) (hilctl.rigidbody)."""
    nftsmc_command(q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat, gains, out)
    Xs = np.empty((q_d.size, 6, 6))
    rigidbody.forward_kinematics(links, q_hat, Xs)
    rigidbody.rnea_at(links, base_acc, Xs, qd_hat, out[2], out[3])


class ComputedTorquePD(Controller):
    """τ = M0(q̂)[q̈_d + Kp·e + Kd·ė − â] + n0(q̂, q̂̇)."""

    name = "ctc-pd"

    def __init__(self, model, kp: np.ndarray, kd: np.ndarray, friction=None):
        super().__init__(model, friction)
        self.kp, self.kd = np.asarray(kp, float), np.asarray(kd, float)
        self._zero = np.zeros(model.nv)

    def compute(self, q_d, qd_d, qdd_d, q_hat, qd_hat, a_hat):
        e = q_d - q_hat
        ed = qd_d - qd_hat
        qdd_cmd = qdd_d + self.kp * e + self.kd * ed - a_hat
        return self.torque(q_hat, qd_hat, qdd_cmd), e, self._zero
