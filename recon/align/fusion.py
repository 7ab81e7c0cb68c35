"""Dense depth fusion of the global alignment: each pixel's depth minimising its own terms of the
objective with poses and edges fixed (the 1-D convex ray-depth solver), on the LM samples and at
full resolution (with the exact full-resolution gradient), and the full-resolution loss."""

from __future__ import annotations

from typing import Any

import torch

from recon.align.options import AlignOptions
from recon.align.problem import Layout, Problem, State, ViewSamples, pixel_rays, sample_rays


def solve_ray_depth(A: torch.Tensor, B2: torch.Tensor, Wt: torch.Tensor, dist: str,
                    iters: int, t_start: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pixel, t minimising sum_m Wt_m * f(t - A_m, B2_m) with f = sqrt(d^2 + B2) ("l1") or
    d^2 + B2 ("l2"): the distance along the ray t to points at ray coordinate A_m and squared
    distance B2_m from the ray. (m, P) inputs -> (t (P,), objective (P,)).

    l2: closed form. l1 (convex in t): start from the better of the weighted mean and the
    weighted median (or from `t_start`), then per iteration a Newton step if it lowers the
    objective, else a Weiszfeld step (which always does) - monotone, quadratic near the optimum.
    """
    wsum = Wt.sum(0)
    t = (Wt * A).sum(0) / wsum.clamp_min(1e-30)
    if dist == "l2":
        return t, (Wt * ((t - A) ** 2 + B2)).sum(0)
    has = Wt > 0
    inf = torch.tensor(float("inf"), dtype=A.dtype, device=A.device)
    lo = torch.where(has, A, inf).amin(0)
    hi = torch.where(has, A, -inf).amax(0)
    none = wsum <= 0
    lo = torch.where(none, torch.zeros_like(lo), lo)
    hi = torch.where(none, torch.zeros_like(hi), hi)
    t = torch.minimum(torch.maximum(t, lo), hi)

    def objective(x: torch.Tensor) -> torch.Tensor:
        return (Wt * ((x - A) ** 2 + B2).sqrt()).sum(0)

    if t_start is not None:
        t = torch.where(none, t, torch.minimum(torch.maximum(t_start.to(t.dtype), lo), hi))
    else:
        # start from the better of the weighted mean and the weighted median (exact when B2 = 0)
        As, order = torch.sort(torch.where(has, A, inf), dim=0)
        cw = torch.cumsum(torch.gather(Wt, 0, order), 0)
        k = torch.searchsorted(cw.T.contiguous(), (0.5 * wsum)[:, None]).clamp_max(A.shape[0] - 1)
        med = torch.where(none, t, torch.gather(As, 0, k.T)[0])
        t = torch.where(objective(med) < objective(t), med, t)
    tiny = 1e-12 * (hi.abs() + lo.abs() + 1e-30)
    for _ in range(iters):
        d = t - A
        n = (d * d + B2).sqrt().clamp_min(tiny)
        om = Wt / n
        f = (Wt * n).sum(0)  # objective at t
        g = (om * d).sum(0)
        h = (om * B2 / (n * n)).sum(0)
        t_w = (om * A).sum(0) / om.sum(0).clamp_min(1e-30)  # Weiszfeld: a guaranteed descent step
        t_n = torch.where(h > 0, t - g / h, t_w)  # Newton: quadratic near the optimum
        t_n = torch.minimum(torch.maximum(torch.nan_to_num(t_n, nan=0.0), lo), hi)
        t = torch.where(objective(t_n) < f, t_n, t_w)
    return t, objective(t)


def ray_terms(z: torch.Tensor, rhat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Camera-frame points z (m, P, 3) and unit rays (P, 3) -> ray coordinates and squared distances."""
    A = (z * rhat).sum(-1)
    perp = torch.linalg.cross(z, rhat.expand_as(z), dim=-1)  # no cancellation, unlike |z|^2 - A^2
    return A, (perp * perp).sum(-1)


def clamp_positive(t: torch.Tensor, has: torch.Tensor) -> torch.Tensor:
    """Clamp ray distances to a small positive floor (the constrained 1-D minimiser, since convex)."""
    ref = t[has].abs().median() if has.any() else torch.ones((), dtype=t.dtype, device=t.device)
    return t.clamp_min(1e-3 * float(ref))


def fuse_samples(state: State, views: list["ViewSamples"], opts: AlignOptions) -> tuple[float, list[torch.Tensor]]:
    """Exact per-sample depths for fixed poses/edges: (sample loss, log-depths per view)."""
    total, lams = 0.0, []
    for vs in views:
        ray = sample_rays(state, vs)
        rnorm = ray.norm(dim=-1)
        Rk, Ck = state.R[vs.k], state.C[vs.k]
        e = vs.edge_idx
        Mt = (torch.exp(state.s[e])[:, None, None] * state.Q[e]).transpose(1, 2) @ Rk  # (m, 3, 3)
        b = (state.tau[e] - Ck) @ Rk  # (m, 3)
        A, B2 = ray_terms(torch.matmul(vs.X, Mt) + b[:, None], ray / rnorm[:, None])
        has = vs.W.sum(0) > 0
        t, _ = solve_ray_depth(A, B2, vs.W, opts.dist, opts.fusion_iters)
        t = clamp_positive(t, has)
        d = t[None] - A
        f = d * d + B2
        total += float((vs.W * (f.sqrt() if opts.dist == "l1" else f)).sum())
        lams.append(torch.log(t / rnorm))
    return total, lams


def fuse_depth(prob: Problem, state: State, k: int, opts: AlignOptions, t_start: torch.Tensor | None = None,
               iters: int | None = None, grad: torch.Tensor | None = None,
               lay: "Layout | None" = None) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Full-resolution depth of view k minimising each pixel's terms of the objective with poses
    and edges fixed (float32 arithmetic, component-major arrays). Returns (depth (HW,) float64,
    0 where no prediction; the ray distances t for a warm start; the view's share of the
    objective). (torch sums float32 pairwise, accurate to ~1e-7 relative.)

    With `grad` (and `lay`), the gradient of the objective over the camera and edge parameters
    at these depths (the LM's parametrisation; no depth term since the depths are optimal) is
    added to `grad`, computed in camera k's frame from the same points."""
    cam = prob.intrinsics[k]
    dt, f64 = torch.float32, torch.float64
    ray = pixel_rays(state.intr[k], cam.width, cam.height)
    rnorm = ray.norm(dim=-1)
    rhat = (ray / rnorm[:, None]).T.contiguous().to(dt)  # (3, HW)
    Rk, Ck = state.R[k], state.C[k]
    sides = [prob.sides[si] for si in prob.view_sides[k]]
    m, HW = len(sides), rhat.shape[1]
    Z = torch.empty(3, m, HW, dtype=dt, device=rhat.device)  # camera-frame points of every side
    Wt = torch.empty(m, HW, dtype=dt, device=rhat.device)
    for j, side in enumerate(sides):
        e = side.edge
        M = (Rk.T @ (torch.exp(state.s[e]) * state.Q[e])).to(dt)  # pair frame -> camera k, linear part
        b = (Rk.T @ (state.tau[e] - Ck)).to(dt)
        Z[:, j] = torch.addmm(b[:, None], M, side.points)
        torch.mul(side.weight, side.norm, out=Wt[j])
    A = Z[0] * rhat[0] + Z[1] * rhat[1] + Z[2] * rhat[2]  # ray coordinate
    B2 = torch.zeros_like(A)
    for i in range(3):  # squared distance from the ray, without cancellation
        perp = Z[i] - A * rhat[i]
        B2 += perp * perp
    has = Wt.sum(0) > 0
    t, _ = solve_ray_depth(A, B2, Wt, opts.dist, opts.fusion_iters if iters is None else iters, t_start)
    t = clamp_positive(t, has)
    d = t[None] - A
    f = d * d + B2
    n = f.sqrt()
    loss = float((Wt * (n if opts.dist == "l1" else f)).sum())
    depth = torch.where(has, t.to(f64) / rnorm, torch.zeros_like(rnorm))
    if grad is not None:
        xc = t[None] * rhat  # (3, HW) camera-frame point of each pixel
        om = Wt / n.clamp_min(1e-30) if opts.dist == "l1" else 2.0 * Wt
        omr = om[None] * (xc[:, None] - Z)  # (3, m, HW) weighted residuals in camera k's frame
        S = omr.sum(-1).T.to(f64)  # (m, 3)
        Srz = torch.einsum("imp,jmp->mij", omr, Z).to(f64)  # sum_p omr_i z_j per side
        e_idx = torch.tensor([s.edge for s in sides], device=Z.device)
        c = (Ck[None] - state.tau[e_idx]) @ Rk  # R^T (C - tau) per side, (m, 3)
        cross_rz = torch.stack([Srz[:, 1, 2] - Srz[:, 2, 1], Srz[:, 2, 0] - Srz[:, 0, 2], Srz[:, 0, 1] - Srz[:, 1, 0]], 1)
        rot_e = (cross_rz + torch.linalg.cross(S, c, dim=-1)) @ Rk.T
        o = lay.edge_offset + 7 * e_idx
        tr = -(S @ Rk.T)
        for q in range(3):
            grad.index_add_(0, o + q, rot_e[:, q])
            grad.index_add_(0, o + 4 + q, tr[:, q])
        grad.index_add_(0, o + 3, -(torch.diagonal(Srz, dim1=1, dim2=2).sum(-1) + (S * c).sum(-1)))
        Ssum = omr.sum(1)  # (3, HW): all sides of each pixel
        Sxs = (xc @ Ssum.T).to(f64)  # sum_p xc_i Ssum_j
        oc = k * lay.nc
        grad[oc : oc + 3] += Rk @ torch.stack([Sxs[1, 2] - Sxs[2, 1], Sxs[2, 0] - Sxs[0, 2], Sxs[0, 1] - Sxs[1, 0]])
        grad[oc + 3 : oc + 6] += Rk @ Ssum.sum(-1).to(f64)
        col = 6
        if opts.optimize_focal:
            grad[oc + col] += -(Sxs[0, 0] + Sxs[1, 1])
            col += 1
        if opts.optimize_pp:
            zd = t / rnorm.to(dt)
            grad[oc + col] += -((zd * Ssum[0]).sum().to(f64) / state.intr[k, 0])
            grad[oc + col + 1] += -((zd * Ssum[1]).sum().to(f64) / state.intr[k, 1])
    return depth, t, loss


def full_loss(prob: Problem, R: torch.Tensor, C: torch.Tensor, intr: torch.Tensor, depths: list[torch.Tensor],
              sigma: torch.Tensor, Q: torch.Tensor, tau: torch.Tensor, dist: str) -> tuple[float, dict[str, Any]]:
    """The objective at full resolution and per-edge residual summaries.

    Points are computed in float32 relative to each view's camera centre (so that the rounding
    does not depend on where the world origin is); torch's pairwise float32 sums per side are
    accumulated in float64."""
    f32, f64 = torch.float32, torch.float64
    total = 0.0
    per_edge: dict[str, dict[str, float]] = {}
    local = []  # world points minus the camera centre, float32, (3, HW)
    for k, cam in enumerate(prob.intrinsics):
        ray = pixel_rays(intr[k].to(f64), cam.width, cam.height)
        local.append((R[k].to(f64) @ (depths[k].reshape(-1).to(f64)[:, None] * ray).T).to(f32))
    for side in prob.sides:
        e, k = side.edge, side.view
        A = (sigma[e] * Q[e]).to(f32)
        b = (tau[e] - C[k]).to(f32)
        diff = local[k] - torch.addmm(b[:, None], A, side.points)
        n = (diff[0] * diff[0] + diff[1] * diff[1] + diff[2] * diff[2]).sqrt()
        w = side.weight
        term = float((w * (n if dist == "l1" else n * n)).sum()) * side.norm
        total += term
        d = per_edge.setdefault(prob.pairs[e].key, {})
        wsum = float(w.sum())
        d[f"loss_{side.role}"] = term
        d[f"mean_residual_{side.role}"] = float((w * n).sum()) / max(wsum, 1e-300)
        d[f"median_residual_{side.role}"] = float(n[w > 0].median().item()) if wsum > 0 else float("nan")
        d[f"n_points_{side.role}"] = int((w > 0).sum().item())
        d["scale"] = float(sigma[e])
    return total, per_edge
