"""Entropic optimal transport with dustbins (spec §2.10, reference `models/ot.py`).

Layout: rows = 3D points + dustbin, columns = 2D points + dustbin. In a batch, sample b's
dustbin row sits right after its M_b real rows (so its plan is ``P[b, :M_b + 1]``); rows past
it are padding that carries no mass.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def pairwise_l2(x: Tensor, y: Tensor, clamp: float) -> Tensor:
    """(B, M, C), (B, N, C) -> (B, M, N) Euclidean distances (bpnpnet ``pairwiseL2Dist``)."""
    x_sq = x.pow(2).sum(-1, keepdim=True)
    y_sq = y.pow(2).sum(-1, keepdim=True)
    dist = torch.baddbmm(y_sq.transpose(-2, -1), x, y.transpose(-2, -1), alpha=-2)
    return dist.add_(x_sq).clamp_min_(clamp).sqrt_()


class TransportCost(nn.Module):
    """(B, M, C) 3D and (B, N, C) 2D features -> (B, M, N) OT cost, their Euclidean distances.

    Always float32, also under bf16 autocast: the cost is divided by ε = 0.1, which would amplify
    bf16 rounding (~4e-3) to ~4 % in the plan. A module, so that forward hooks see its inputs
    (the final descriptors) and the cost.
    """

    def __init__(self, clamp: float) -> None:
        super().__init__()
        self.clamp = clamp

    def forward(self, f3: Tensor, f2: Tensor) -> Tensor:
        with torch.autocast(f3.device.type, enabled=False):
            return pairwise_l2(f3.float(), f2.float(), self.clamp)


def augment_cost(cost: Tensor, rows: Tensor, bin_cost: Tensor) -> Tensor:
    """(B, M_max, N) -> (B, M_max + 1, N + 1): dustbin cost on sample b's row M_b and column N.

    ``rows`` (B,) holds the true M_b; entries past the dustbin row are padding (set to bin_cost,
    their value never matters).
    """
    m_max, n = cost.shape[1:]
    bin_cost = bin_cost.to(cost.dtype)
    out = F.pad(cost, (0, 1, 0, 1))
    past_rows = torch.arange(m_max + 1, device=cost.device)[None, :, None] >= rows[:, None, None]
    out.masked_fill_(past_rows, bin_cost)
    out[:, :, n] = bin_cost
    return out


def log_sinkhorn(
    cost: Tensor, rows: Tensor, cols: int, eps: float, iters: int, tol: float
) -> tuple[Tensor, Tensor]:
    """Log-domain Sinkhorn on the augmented cost; returns (log P, iterations run per sample).

    Marginals are uniform with dustbin masses N and M_b, normalised by M_b + N. The potentials
    follow the reference's iterates, u ← ε(log μ − LSE_n((−C + v)/ε)) (the reference's
    u + ε(log μ − LSE((−C + u + v)/ε)), simplified), then v likewise with the new u, and a
    sample stops, as in the reference, once ‖u − u_prev‖₂ < tol while the others go on.

    Each log-sum-exp is a stabilised matrix-vector product with K = exp(−C/ε − max) instead of
    an (M+1)×(N+1) elementwise pass per half-step. K and the products are float32 (a fixed
    1e-7 relative perturbation of the problem), the potentials float64: with float32 potentials
    their rounding alone gives ‖Δu‖₂ ≈ 1e-7·√M, for M ≳ 250 the tolerance itself, and the
    stopping point would be decided by noise (the reference's C case never stops; here A/B stop
    after 7 iterations as in the reference, C after 8). Costs lie in [0, 2] plus the dustbin,
    so one shift per sample keeps exp() in range.
    """
    with torch.autocast(cost.device.type, enabled=False):
        cost = cost.float()
        batch, height, width = cost.shape
        r = torch.arange(height, device=cost.device)[None, :]
        valid = r <= rows[:, None]
        padded = not bool(valid.all())
        m = rows.to(torch.float64)[:, None]
        total = (m + cols).clamp(min=1)
        mu = torch.where(r < rows[:, None], 1.0, torch.where(valid, float(cols), 0.0)) / total
        c = torch.arange(width, device=cost.device)[None, :]
        nu = torch.where(c < cols, 1.0, m) / total

        kernel = cost.mul(-1.0 / eps)
        if padded:
            kernel.masked_fill_(~valid[:, :, None], float("-inf"))
        shift = kernel.amax((1, 2)).detach()[:, None]
        kernel = kernel.sub_(shift[:, :, None]).exp_()
        # Potentials are kept divided by ε: U = u/ε, V = v/ε, so that
        # U ← log μ − LSE_n(−C/ε + V) and V ← log ν − LSE_m(−C/ε + U).
        log_mu = torch.log(mu + 1e-8) - shift
        log_nu = torch.log(nu + 1e-8) - shift
        u = torch.where(valid, 0.0, float("-inf")).double()  # padding rows carry no mass
        v = log_nu.new_zeros(batch, width)
        active = torch.ones(batch, dtype=torch.bool, device=cost.device)
        done = torch.zeros(batch, dtype=torch.long, device=cost.device)
        for _ in range(iters):
            v_max = v.amax(1, keepdim=True).detach()
            lse = torch.bmm(kernel, (v - v_max).exp().float()[..., None]).squeeze(-1).double()
            if padded:  # all-zero kernel rows: log(1) keeps them and their gradient finite
                lse = torch.where(valid, lse, 1.0)
            u_new = log_mu - lse.log() - v_max
            if padded:
                u_new = torch.where(valid, u_new, float("-inf"))
            u_max = u_new.amax(1, keepdim=True).detach()
            lse = torch.bmm((u_new - u_max).exp().float()[:, None, :], kernel).squeeze(1).double()
            v_new = log_nu - lse.log() - u_max
            delta = u_new - u
            err = eps * torch.linalg.vector_norm(delta.nan_to_num() if padded else delta, dim=1)
            if batch > 1:
                u = torch.where(active[:, None], u_new, u)
                v = torch.where(active[:, None], v_new, v)
            else:
                u, v = u_new, v_new
            done = done + active.long()
            active = active & (err >= tol)
            if not bool(active.any()):
                break
        log_p = (u.float()[:, :, None] + v.float()[:, None, :]).add_(cost, alpha=-1.0 / eps)
        return log_p, done
