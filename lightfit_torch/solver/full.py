r"""The full problem of the paper, all 3 + 5N unknowns: the fixed-iteration polish's problem.

:func:`lightfit_torch.fit.refine_lights` (the polish that ``refine.onnx`` exports) runs the
driver (``driver``) on this problem, as the paper does: ambient, radiances and the directions'
tangent coordinates move together. Non-negativity by projection with an active set: a radiance
at zero whose gradient points below zero is held for the step, and every step is clipped at
zero. With ``ka = 0`` the ambient is not an unknown at all.

Jacobian. Write :math:`\Phi = [k_a \mathbf 1, C]` (P x (1+N)) with
:math:`C_{pk} = \max(0, n_p\cdot d_k)`, and :math:`G_{p,(a,k)} = [n_p \cdot d_k > 0]\,
(n_p \cdot t_{ka})` for the tangents :math:`t_{k1}, t_{k2}` of :math:`d_k`. The residual of
channel c is linear in :math:`(A_c, S_{\cdot c})` with Jacobian :math:`\Phi`, and its
derivative in tangent coordinate (a, k) is :math:`S_{kc} G_{\cdot,(a,k)}`. Every block of
:math:`J^\top J` and :math:`J^\top r` therefore comes from the small Gram matrix of
:math:`X = [\Phi, G]` (P x (1 + 3N)) and from :math:`X^\top R`: the 3P x (3 + 5N) Jacobian is
never formed (:func:`normal_equations`). These products are written out by hand, not taken by
``torch.func``, because the polish must trace to ONNX; ``tests/test_refine.py`` checks them
against ``torch.func.jacfwd`` of ``model.shade`` in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from lightfit_torch.frames import tangent_basis
from lightfit_torch.solver.driver import Linearization
from lightfit_torch.solver.varpro import rotate

__all__ = ["FullProblem", "normal_equations"]


def normal_equations(
    targets: torch.Tensor,
    normals: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: float | torch.Tensor = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss-Newton normal equations of the fit at the given lights, without forming J.

    Unknowns are ordered channel by channel, ``[A_c, S_1c .. S_Nc]`` for c = R, G, B, then the
    tangent coordinates of the directions, first along ``t1`` of every light, then along
    ``t2`` (tangents from ``frames.tangent_basis``, moved by the exponential map
    ``projection.rotate``).

    Args:
        targets: (B, P, 3) probe radiances to match.
        normals: (P, 3) unit probe normals.
        ambient: (B, 3); directions: (B, N, 3) unit; radiance: (B, N, 3).
        ka: ambient coefficient.

    Returns:
        hessian (B, 3 + 5N, 3 + 5N) = J^T J, gradient (B, 3 + 5N) = J^T r and
        cost (B,) = 0.5 ||r||^2, with r = shade(...) - targets.
    """
    ka = torch.as_tensor(ka, dtype=targets.dtype, device=targets.device).reshape(1, 1)
    return _normal_equations(
        targets.transpose(-1, -2), normals.T, ambient, directions, radiance, ka
    )


def _normal_equations(
    targets_t: torch.Tensor,
    normals_t: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`normal_equations` on transposed targets (B, 3, P) and normals (3, P), ka (1, 1).

    Everything large is laid out with the P probe points innermost, so that the masks and
    products run over long contiguous rows.
    """
    batch, n_lights, _ = directions.shape
    n_points = normals_t.shape[-1]
    t1, t2 = tangent_basis(directions)
    # One product gives n.d, n.t1 and n.t2; one mask makes X^T = [C, G1, G2]^T (B, 3N, P).
    design = torch.cat((directions, t1, t2), dim=1) @ normals_t
    lit = (design[:, :n_lights] > 0).to(targets_t.dtype)
    # Out of place: the ONNX tracer drops an in-place product through a view.
    design = (
        design.view(batch, 3, n_lights * n_points) * lit.view(batch, 1, n_lights * n_points)
    ).view(batch, 3 * n_lights, n_points)
    cosines = design[:, :n_lights]
    residual = torch.baddbmm(
        (ka * ambient).unsqueeze(-1) - targets_t, radiance.transpose(-1, -2), cosines
    )  # (B, 3, P) = shade(...) - targets, transposed
    gram = design @ design.transpose(-1, -2)  # (B, 3N, 3N)
    design_r = design @ residual.transpose(-1, -2)  # (B, 3N, 3)
    column_sums = design.sum(dim=-1)  # (B, 3N): the ambient column's products, over ka
    residual_sums = residual.sum(dim=-1)  # (B, 3)

    n_lin = 1 + n_lights
    k_ll = torch.cat(
        (
            torch.cat(
                (ka.expand(batch, 1, 1) ** 2 * n_points, ka * column_sums[:, None, :n_lights]), -1
            ),
            torch.cat((ka * column_sums[:, :n_lights, None], gram[:, :n_lights, :n_lights]), -1),
        ),
        dim=1,
    )  # (B, 1+N, 1+N): Gram of [ka 1, C]
    k_la = torch.cat((ka * column_sums[:, None, n_lights:], gram[:, :n_lights, n_lights:]), dim=1)
    s_rep = radiance.repeat(1, 2, 1)  # (B, 2N, 3): S_k for each angle unknown
    eye3 = torch.eye(3, dtype=targets_t.dtype, device=targets_t.device)
    h_ll = torch.einsum("cd,bij->bcidj", eye3, k_ll).reshape(batch, 3 * n_lin, 3 * n_lin)
    h_la = (k_la.unsqueeze(1) * s_rep.transpose(-1, -2).unsqueeze(-2)).reshape(
        batch, 3 * n_lin, 2 * n_lights
    )
    h_aa = gram[:, n_lights:, n_lights:] * (s_rep @ s_rep.transpose(-1, -2))
    hessian = torch.cat(
        (torch.cat((h_ll, h_la), dim=-1), torch.cat((h_la.transpose(-1, -2), h_aa), dim=-1)),
        dim=-2,
    )
    g_lin = (
        torch.cat(((ka * residual_sums).unsqueeze(1), design_r[:, :n_lights]), dim=1)
        .transpose(-1, -2)
        .reshape(batch, 3 * n_lin)
    )
    g_ang = (design_r[:, n_lights:] * s_rep).sum(dim=-1)
    gradient = torch.cat((g_lin, g_ang), dim=-1)
    cost = 0.5 * residual.square().sum(dim=(-1, -2))
    return hessian, gradient, cost


@dataclass
class FullProblem:
    """B problems of all 3 + 5N unknowns for the driver (``driver.Problem``).

    A point is ``(ambient (B, 3), directions (B, N, 3) unit, radiance (B, N, 3))``, >= 0.

    Attributes:
        targets_t: (B, 3, P) probe radiances, channels in rows; normals_t: (3, P).
        ka: (1, 1) ambient coefficient; goal: (B,) exact-fit cost (0: never).
    """

    targets_t: torch.Tensor
    normals_t: torch.Tensor
    ka: torch.Tensor
    goal: torch.Tensor

    def select(self, index: torch.Tensor) -> FullProblem:
        return FullProblem(self.targets_t[index], self.normals_t, self.ka, self.goal[index])

    def linearize(self, point) -> Linearization:
        hessian, gradient, cost = _normal_equations(self.targets_t, self.normals_t, *point, self.ka)
        return Linearization(point, cost, gradient, hessian)

    def held(self, point, gradient: torch.Tensor) -> torch.Tensor:
        """Radiances at zero whose gradient pushes them below zero; the ambient when ka = 0."""
        ambient, _, radiance = point
        batch, n_lights, _ = radiance.shape
        n_lin = 3 * (1 + n_lights)
        x_lin = torch.cat((ambient.unsqueeze(-2), radiance), dim=-2).transpose(-1, -2)
        held_lin = (x_lin.reshape(batch, n_lin) <= 0) & (gradient[:, :n_lin] > 0)
        ambient_slot = torch.arange(n_lin, device=gradient.device) % (1 + n_lights) == 0
        held_lin = held_lin | (ambient_slot & (self.ka.reshape(-1, 1) == 0))
        return torch.cat((held_lin, torch.zeros_like(gradient[:, n_lin:], dtype=torch.bool)), -1)

    def retract(self, point, step: torch.Tensor):
        """Linear unknowns moved and clipped at zero, directions by the exponential map."""
        ambient, directions, radiance = point
        batch, n_lights, _ = directions.shape
        n_lin = 3 * (1 + n_lights)
        linear = torch.cat((ambient.unsqueeze(-2), radiance), dim=-2)  # (B, 1+N, 3)
        x_lin = linear.transpose(-1, -2).reshape(batch, n_lin)  # channel-major, as the unknowns
        moved = (x_lin + step[:, :n_lin]).clamp_min(0.0)
        moved = moved.reshape(batch, 3, 1 + n_lights).transpose(-1, -2)
        turned = rotate(directions, step[:, n_lin:].reshape(batch, 2, n_lights))
        return moved[:, 0], turned, moved[:, 1:]
