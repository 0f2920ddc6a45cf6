"""Small dynamics with analytic Jacobians and known answers, for tests and benchmarks.

- :class:`LinearDynamics`: ``x_{k+1} = A x_k + B u_k`` (time invariant), with
  :func:`lqr_riccati` (finite-horizon discrete Riccati recursion) and :func:`lqr_batch`
  (the same LQ problem solved as one linear system in U).
- :class:`Pendulum`: torque-driven damped pendulum, semi-implicit Euler.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LinearDynamics", "Pendulum", "lqr_batch", "lqr_riccati"]


class LinearDynamics:
    """``x_{k+1} = A x_k + B u_k`` with ``A`` [n, n], ``B`` [n, m]."""

    def __init__(self, A: np.ndarray, B: np.ndarray) -> None:
        self.A = np.asarray(A, dtype=np.float64)
        self.B = np.asarray(B, dtype=np.float64)
        if self.A.ndim != 2 or self.A.shape[0] != self.A.shape[1]:
            raise ValueError(f"A must be square, got {self.A.shape}")
        if self.B.ndim != 2 or self.B.shape[0] != self.A.shape[0]:
            raise ValueError(f"B must be [{self.A.shape[0]}, m], got {self.B.shape}")
        self.state_dim, self.control_dim = self.B.shape

    def f(self, x: np.ndarray, u: np.ndarray, k: int = 0) -> np.ndarray:
        return self.A @ x + self.B @ u

    def jacobians(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N = X.shape[0]
        return np.repeat(self.A[None], N, axis=0), np.repeat(self.B[None], N, axis=0)


def lqr_riccati(
    A: np.ndarray, B: np.ndarray, P: np.ndarray, Q: np.ndarray, R: np.ndarray, N: int
) -> np.ndarray:
    """Gains [N, m, n] of ``min sum 0.5(x'Px + u'Ru) + 0.5 x_N'Q x_N``, ``u_k = K_k x_k``.

    Backward recursion ``S_N = Q``, ``K_k = -(R + B'S B)^-1 B'S A``,
    ``S_k = P + A'S A + A'S B K_k``.
    """
    S = Q.copy()
    gains = np.empty((N, B.shape[1], A.shape[0]))
    for k in range(N - 1, -1, -1):
        K = -np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
        gains[k] = K
        S = P + A.T @ S @ A + A.T @ S @ B @ K
        S = 0.5 * (S + S.T)
    return gains


def lqr_batch(
    A: np.ndarray,
    B: np.ndarray,
    P: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    x0: np.ndarray,
    N: int,
) -> np.ndarray:
    """Optimal controls [N, m] of the same LQ problem from ``x0``, as one linear system.

    Stacks ``X = S_x x0 + S_u U`` and solves ``(R_bar + S_u' Q_bar S_u) U = -S_u' Q_bar S_x x0``.
    """
    n, m = B.shape
    Sx = np.zeros(((N + 1) * n, n))
    Su = np.zeros(((N + 1) * n, N * m))
    Ak = np.eye(n)
    for k in range(N + 1):
        Sx[k * n : (k + 1) * n] = Ak
        Ak = A @ Ak
    for k in range(1, N + 1):
        for j in range(k):
            Su[k * n : (k + 1) * n, j * m : (j + 1) * m] = np.linalg.matrix_power(A, k - 1 - j) @ B
    Qbar = np.zeros(((N + 1) * n, (N + 1) * n))
    for k in range(N):
        Qbar[k * n : (k + 1) * n, k * n : (k + 1) * n] = P
    Qbar[N * n :, N * n :] = Q
    Rbar = np.kron(np.eye(N), R)
    H = Rbar + Su.T @ Qbar @ Su
    U = np.linalg.solve(H, -Su.T @ Qbar @ Sx @ x0)
    return U.reshape(N, m)


class Pendulum:
    """Damped pendulum, state ``[theta, omega]`` [rad, rad/s], control torque [N m].

    ``omega' = omega + dt (-(g/l) sin(theta) - b omega + u / (mass l^2))``,
    ``theta' = theta + dt omega'`` (semi-implicit Euler).
    """

    state_dim = 2
    control_dim = 1

    def __init__(
        self, dt: float = 0.05, g: float = 9.81, length: float = 1.0, mass: float = 1.0,
        damping: float = 0.1,
    ) -> None:
        self.dt, self.g, self.length, self.mass, self.damping = dt, g, length, mass, damping

    def f_batch(self, X: np.ndarray, U: np.ndarray, k: int = 0) -> np.ndarray:
        """Batched f: [B, 2], [B, 1] -> [B, 2]."""
        return np.stack([self.f(x, u, k) for x, u in zip(X, U)])

    def f(self, x: np.ndarray, u: np.ndarray, k: int = 0) -> np.ndarray:
        th, om = x
        acc = (-(self.g / self.length) * np.sin(th) - self.damping * om
               + u[0] / (self.mass * self.length**2))
        om_n = om + self.dt * acc
        return np.array([th + self.dt * om_n, om_n])

    def jacobians(self, X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N = X.shape[0]
        dt = self.dt
        dacc_dth = -(self.g / self.length) * np.cos(X[:, 0])
        dacc_dom = -self.damping
        dacc_du = 1.0 / (self.mass * self.length**2)
        A = np.zeros((N, 2, 2))
        A[:, 1, 0] = dt * dacc_dth
        A[:, 1, 1] = 1.0 + dt * dacc_dom
        A[:, 0, 0] = 1.0 + dt * A[:, 1, 0]
        A[:, 0, 1] = dt * A[:, 1, 1]
        B = np.zeros((N, 2, 1))
        B[:, 1, 0] = dt * dacc_du
        B[:, 0, 0] = dt * B[:, 1, 0]
        return A, B
