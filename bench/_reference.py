"""The reference solver of the benchmarks: scipy.optimize.least_squares on the same model.

Directions are parametrised by the two angles of METHOD.md, d = (sin t cos p, sin t sin p,
cos t) in the world frame, radiances bounded below by zero (method 'trf'), with the analytic
Jacobian. One problem at a time, as a user of scipy would solve it.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares


def _unpack(x: np.ndarray, n_lights: int):
    ambient = x[:3]
    radiance = x[3 : 3 + 3 * n_lights].reshape(n_lights, 3)
    angles = x[3 + 3 * n_lights :].reshape(n_lights, 2)
    t, p = angles[:, 0], angles[:, 1]
    directions = np.stack((np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)), axis=-1)
    d_t = np.stack((np.cos(t) * np.cos(p), np.cos(t) * np.sin(p), -np.sin(t)), axis=-1)
    d_p = np.stack((-np.sin(t) * np.sin(p), np.sin(t) * np.cos(p), np.zeros_like(t)), axis=-1)
    return ambient, radiance, directions, d_t, d_p


def pack(ambient: np.ndarray, directions: np.ndarray, radiance: np.ndarray) -> np.ndarray:
    d = directions / np.linalg.norm(directions, axis=-1, keepdims=True)
    t = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
    p = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate((ambient, radiance.reshape(-1), np.stack((t, p), axis=-1).reshape(-1)))


def unpack(x: np.ndarray, n_lights: int):
    ambient, radiance, directions, _, _ = _unpack(x, n_lights)
    return ambient, directions, radiance


def solve(targets: np.ndarray, normals: np.ndarray, x0: np.ndarray, n_lights: int, ka: float = 1.0):
    """Fit one problem; targets (P, 3), normals (P, 3). Returns the solution vector."""
    n_points = normals.shape[0]

    def residual(x):
        ambient, radiance, directions, _, _ = _unpack(x, n_lights)
        cos = np.maximum(normals @ directions.T, 0.0)
        return (ka * ambient + cos @ radiance - targets).reshape(-1)

    def jacobian(x):
        ambient, radiance, directions, d_t, d_p = _unpack(x, n_lights)
        dots = normals @ directions.T
        lit = (dots > 0).astype(float)
        cos = dots * lit
        jac = np.zeros((n_points, 3, x.size))
        for c in range(3):
            jac[:, c, c] = ka
            jac[:, c, 3 + c : 3 + 3 * n_lights : 3] = cos
            jac[:, c, 3 + 3 * n_lights :: 2] = lit * (normals @ d_t.T) * radiance[:, c]
            jac[:, c, 4 + 3 * n_lights :: 2] = lit * (normals @ d_p.T) * radiance[:, c]
        return jac.reshape(n_points * 3, x.size)

    lower = np.full(x0.size, -np.inf)
    lower[: 3 + 3 * n_lights] = 0.0
    if ka == 0:
        lower[:3], upper_ambient = 0.0, 1e-12
    else:
        upper_ambient = np.inf
    upper = np.full(x0.size, np.inf)
    upper[:3] = upper_ambient
    x0 = x0.copy()
    x0[: 3 + 3 * n_lights] = np.clip(x0[: 3 + 3 * n_lights], 0.0, None)
    x0[:3] = np.minimum(x0[:3], upper_ambient * 0.5 if ka == 0 else np.inf)
    result = least_squares(residual, x0, jac=jacobian, bounds=(lower, upper), method="trf")
    return result.x, result.nfev


def spread_directions(n_lights: int) -> np.ndarray:
    """The paper's start: directions spread fairly evenly (a Fibonacci lattice)."""
    i = np.arange(n_lights) + 0.5
    z = 1.0 - 2.0 * i / n_lights
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack((r * np.cos(phi), z, r * np.sin(phi)), axis=-1)


def starts(targets: np.ndarray, n_lights: int, count: int, seed: int = 0):
    """`count` starts: the paper's (radiances 0.5 x the mean target, spread directions)
    and random directions after it."""
    rng = np.random.default_rng(seed)
    level = max(float(targets.mean()), 1e-6)
    out = []
    for s in range(count):
        if s == 0:
            directions = spread_directions(n_lights)
        else:
            directions = rng.normal(size=(n_lights, 3))
        radiance = np.full((n_lights, 3), 0.5 * level)
        out.append(pack(np.full(3, 0.5 * level), directions, radiance))
    return out
