r"""The variable-projection problem, linearized with ``torch.func``: the torch backend's core.

The radiances enter the model linearly. For fixed nonlinear parameters (each light's direction
and, for a model that has them, its shape parameters) the best ambient and radiances solve a
small linear least-squares problem, the same (1 + N) x (1 + N) one for the three channels,
since every channel sees the same design :math:`\Phi = [k_a \mathbf 1, \ell_1 .. \ell_N]`
(:math:`\ell_k` the lobe of light k, ``model.LightModel``). Variable projection (Golub &
Pereyra 1973) solves it exactly at every point and lets the Levenberg-Marquardt driver move
only the nonlinear parameters, on the reduced cost (METHOD.md, section 5)

.. math:: f(\theta) = \tfrac12 \min_{X \ge 0} \lVert \Phi(\theta) X - L \rVert^2 .

Its gradient is the gradient of the full cost at the optimal X. The Gauss-Newton matrix is
Kaufman's (1975): per channel c, :math:`J_c^\top (I - \Phi (\Phi^\top\Phi)^{-1} \Phi^\top)
J_c` with :math:`J_c` the derivative of :math:`\Phi X_c` in :math:`\theta` at fixed X. The
column of :math:`J_c` for slot a of light k is :math:`S_{kc}\, \partial \ell_k / \partial
\theta_{ka}`, so everything comes from the Gram matrix of the rows
:math:`R = [k_a \mathbf 1; \ell; \partial\ell/\partial\theta]` and their products with the
targets and the residual.

Derivatives. :math:`\partial\ell/\partial\theta` comes from forward-mode differentiation
(``torch.func.jvp``) of the model's own lobe function, batched over problems (panoramas x
starts) and lights. Light k's lobe depends on light k's parameters only, so the Jacobian is
block diagonal over lights, and one jvp per parameter slot (seed 1 in that slot of every
light) gives every light's column at once. A direction's two slots are tangent coordinates
about the current direction (``frames.tangent_basis``); the driver's steps move it by the
exponential map (:func:`rotate`), whose derivative at zero is the same.

Non-negativity: the linear problem is solved unconstrained, then again per channel with the
coefficients that came out negative held at zero (one active-set exchange: exact whenever the
second solve stays non-negative, and clipped at zero otherwise). With ``ka = 0`` the ambient
is held at zero throughout.

Unknowns of a step are ordered slot by slot: along t1 of every light, then along t2, then each
shape parameter of every light.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import torch
from torch.func import jvp

from lightfit_torch.frames import tangent_basis
from lightfit_torch.model import DIRECTIONAL, LightModel
from lightfit_torch.solver.driver import Linearization
from lightfit_torch.solver.linalg import nonnegative_linear

__all__ = ["Projected", "rotate"]

# torch.func's forward-mode levels are global to the process: jvp in two Python threads at
# once fails ("Trying to access a forward AD level with an invalid index"), so fits in several
# threads take turns here.
_FORWARD_MODE = threading.Lock()


def rotate(directions: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """Exponential map: move unit (B, N, 3) directions by tangent steps (B, 2, N)."""
    t1, t2 = tangent_basis(directions)
    tangent = step[:, 0].unsqueeze(-1) * t1 + step[:, 1].unsqueeze(-1) * t2
    angle = tangent.norm(dim=-1, keepdim=True)
    safe = angle.clamp_min(1e-12)
    moved = torch.cos(angle) * directions + torch.sin(angle) * tangent / safe
    moved = torch.where(angle > 1e-12, moved, directions + tangent)
    return moved / moved.norm(dim=-1, keepdim=True)


@dataclass
class Projected:
    """B variable-projection problems for the driver (``driver.Problem``).

    A point is ``(directions (B, N, 3) unit, shape (B, N, E), linear (B, 1 + N, 3))``: the
    nonlinear parameters and the optimal ambient (row 0) and radiances there, >= 0.

    Attributes:
        normals: (P, 3) unit probe normals.
        targets_t: (B, 3, P) the probe radiances to match, channels in rows.
        ka: ambient coefficient; hold_ambient: the ambient is held at zero (ka = 0).
        goal: (B,) cost at or below which a problem counts as fitted exactly.
        target_sums: (B, 3) the targets summed over the probe points.
        model: the light model (its lobes are differentiated).
    """

    normals: torch.Tensor
    targets_t: torch.Tensor
    ka: float
    hold_ambient: bool
    goal: torch.Tensor
    target_sums: torch.Tensor
    model: LightModel = DIRECTIONAL

    @staticmethod
    def of(
        targets: torch.Tensor,
        normals: torch.Tensor,
        ka: float,
        tolerance: float,
        model: LightModel = DIRECTIONAL,
    ) -> Projected:
        """Problems from targets (B, P, 3) and normals (P, 3), in the targets' dtype and
        device; ``goal`` = ``tolerance**2`` times half the targets' squared norm."""
        targets_t = targets.transpose(-1, -2).contiguous()
        goal = 0.5 * tolerance**2 * targets_t.square().sum(dim=(-1, -2))
        return Projected(
            normals.to(targets.dtype), targets_t, float(ka), float(ka) == 0.0, goal,
            targets_t.sum(dim=-1), model,
        )  # fmt: skip

    def select(self, index: torch.Tensor) -> Projected:
        return Projected(
            self.normals, self.targets_t[index], self.ka, self.hold_ambient, self.goal[index],
            self.target_sums[index], self.model,
        )  # fmt: skip

    def held(self, point, gradient) -> None:
        return None  # non-negativity is the linear solve's

    def retract(self, point, step: torch.Tensor):
        """Move the nonlinear parameters by a step (B, n) (slot-major, module docstring)."""
        directions, shape, linear = point
        batch, n_lights, _ = directions.shape
        slots = step.reshape(batch, -1, n_lights)
        moved = rotate(directions, slots[:, :2])
        if shape.shape[-1]:
            shape = shape + slots[:, 2:].transpose(-1, -2)
        return moved, shape, linear

    def rows(self, directions: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
        """(B, N + K N, P): the lobes, then their derivative in each of the K slots (two
        tangent coordinates, then the shape parameters), slot-major, by ``torch.func.jvp``."""
        normals, lobes = self.normals, self.model.lobes
        batch, n_lights, _ = directions.shape
        n_slots = 2 + shape.shape[-1]
        t1, t2 = tangent_basis(directions)

        def lobes_at(offsets: torch.Tensor) -> torch.Tensor:  # offsets (B, N, K)
            moved = directions + offsets[..., 0:1] * t1 + offsets[..., 1:2] * t2
            moved = moved / moved.norm(dim=-1, keepdim=True)
            return lobes(normals, moved, shape + offsets[..., 2:])

        zero = directions.new_zeros(batch, n_lights, n_slots)
        eye = torch.eye(n_slots, dtype=zero.dtype, device=zero.device)
        value, slopes = None, []
        with _FORWARD_MODE:
            for slot in range(n_slots):
                value, slope = jvp(lobes_at, (zero,), (eye[slot].expand_as(zero),))
                slopes.append(slope)
        return torch.cat((value, *slopes), dim=1)

    def linearize(self, point) -> Linearization:
        """Optimal linear part, reduced cost, gradient and Kaufman's matrix at a point."""
        directions, shape = point[0], point[1]
        targets_t, ka = self.targets_t, self.ka
        batch, n_lights, _ = directions.shape
        n_points = targets_t.shape[-1]
        m = 1 + n_lights
        rows = self.rows(directions, shape)  # (B, N + KN, P)
        lobes, slopes = rows[:, :n_lights], rows[:, n_lights:]
        # The Gram matrix of [ka 1; rows]: the ambient row's products are ka times row sums.
        gram = rows @ rows.transpose(-1, -2)
        sums = ka * rows.sum(dim=-1)  # (B, N + KN)
        corner = torch.full((batch, 1, 1), ka * ka * n_points, dtype=rows.dtype, device=rows.device)
        phi_phi = torch.cat(
            (
                torch.cat((corner, sums[:, None, :n_lights]), dim=-1),
                torch.cat((sums[:, :n_lights, None], gram[:, :n_lights, :n_lights]), dim=-1),
            ),
            dim=1,
        )  # (B, m, m)
        rhs = torch.cat(
            ((ka * self.target_sums).unsqueeze(1), lobes @ targets_t.transpose(-1, -2)), dim=1
        )  # (B, m, 3) = Phi^T L
        fixed = torch.zeros(m, dtype=torch.bool, device=directions.device)
        if self.hold_ambient:
            fixed[0] = True
        linear, factor = nonnegative_linear(phi_phi, rhs, fixed)  # (B, m, 3): ambient row first
        radiance = linear[:, 1:]
        residual = torch.baddbmm(
            (ka * linear[:, 0]).unsqueeze(-1) - targets_t, radiance.transpose(-1, -2), lobes
        )  # (B, 3, P) = shading - targets
        cost = 0.5 * residual.square().sum(dim=(-1, -2))
        n_slots = slopes.shape[1] // n_lights
        radiance_rep = radiance.repeat(1, n_slots, 1)  # (B, KN, 3): S_k of each unknown
        gradient = ((slopes @ residual.transpose(-1, -2)) * radiance_rep).sum(dim=-1)
        cross = torch.cat((sums[:, None, n_lights:], gram[:, :n_lights, n_lights:]), dim=1)
        # Kaufman's matrix (B, KN, KN), made with every radiance free (a radiance held at zero
        # in one channel only would need a channel's own inverse): still positive
        # semi-definite, and exact wherever nothing is held.
        whitened = torch.linalg.solve_triangular(factor, cross * (~fixed)[:, None], upper=False)
        projected = whitened.transpose(-1, -2) @ whitened
        hessian = (gram[:, n_lights:, n_lights:] - projected) * (
            radiance_rep @ radiance_rep.transpose(-1, -2)
        )
        return Linearization((directions, shape, linear), cost, gradient, hessian)
