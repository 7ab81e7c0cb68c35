"""The Levenberg-Marquardt solver of the global alignment: per-view Gauss-Newton blocks (IRLS for
l1, with the radial correction), the depth-eliminated (Schur complement) reduced system with the
scale constraint, variable projection through the exact depth re-solve, and the full-resolution
quasi-Newton passes."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import torch

from recon.align.fusion import fuse_depth, fuse_samples
from recon.align.options import IRLS_RADIAL_CORRECTION, SLOW_PROGRESS, AlignOptions
from recon.align.problem import Layout, Problem, State, ViewSamples, sample_rays
from recon.align.rotations import skew, so3_exp

logger = logging.getLogger(__name__)


@dataclass
class Linearised:
    """Per-view Gauss-Newton blocks (with the depths still in)."""

    idx: torch.Tensor  # global parameter indices of the view's local block (nc + 7m)
    H: torch.Tensor  # local direct block over cameras + edges
    g: torch.Tensor  # local gradient
    M: torch.Tensor  # (P, nc + 7m) depth-to-block couplings
    h_dd: torch.Tensor  # (P,)
    g_d: torch.Tensor  # (P,)


def edge_maps(state: State, vs: ViewSamples) -> tuple[torch.Tensor, torch.Tensor]:
    """(m, 3, 3) transposed linear parts (sigma Q)^T and (m, 3) translations of the view's edges."""
    e = vs.edge_idx
    return (torch.exp(state.s[e])[:, None, None] * state.Q[e]).transpose(1, 2), state.tau[e]


def linearise_view(state: State, vs: ViewSamples, nc: int, opts: AlignOptions, eps: float,
                   cam_offset: int, edge_offset: int, beta: float = 0.0) -> Linearised:
    """Gauss-Newton blocks of one view's residuals r = X_k(p) - S_e P(p) (IRLS weights for l1).

    Parameters: camera block (left rotation increment, centre, [log focal factor], [cx, cy]),
    per edge (left rotation increment, log-scale, translation), per pixel log-depth. The edge
    Jacobian [[v]_x, -v, -I] (v = sigma Q P) and the rotation columns are used in closed form.
    """
    dt, dev = torch.float64, vs.X.device
    k, e = vs.k, vs.edge_idx
    m, P = vs.X.shape[:2]
    Rk = state.R[k]
    ray = sample_rays(state, vs)
    d = torch.exp(vs.lam)
    xc = d[:, None] * ray
    a = xc @ Rk.T  # (P, 3) = d R ray, also the log-depth Jacobian
    xw = a + state.C[k]
    Mt, tau = edge_maps(state, vs)
    v = torch.matmul(vs.X, Mt)  # (m, P, 3)
    r = xw[None] - v - tau[:, None]
    n = r.norm(dim=-1)
    om = vs.W / n.clamp_min(eps) if opts.dist == "l1" else 2.0 * vs.W
    # camera Jacobian columns as vector fields (P, 3, nc): rotation e_c x a, centre e_c, extras
    eye = torch.eye(3, dtype=dt, device=dev)
    cols = [torch.cross(eye[None].expand(P, 3, 3), a[:, None, :].expand(P, 3, 3), dim=-1).transpose(1, 2),
            eye.expand(P, 3, 3)]
    if opts.optimize_focal:
        xy0 = torch.stack([xc[:, 0], xc[:, 1], torch.zeros_like(d)], -1)
        cols.append(-(xy0 @ Rk.T)[..., None])
    if opts.optimize_pp:
        fx, fy = state.intr[k, 0], state.intr[k, 1]
        cols.append(-(d / fx)[:, None, None] * Rk[:, 0][None, :, None])
        cols.append(-(d / fy)[:, None, None] * Rk[:, 1][None, :, None])
    Jc = torch.cat(cols, -1)  # (P, 3, nc)
    om_s = om.sum(0)
    omr = om[..., None] * r
    omr_s = omr.sum(0)
    h_dd = om_s * (a * a).sum(-1)
    g_d = (a * omr_s).sum(-1)
    h_cd = om_s[:, None] * torch.einsum("pic,pi->pc", Jc, a)
    H_cc = torch.einsum("pic,pid->cd", Jc * om_s[:, None, None], Jc)
    g_c = torch.einsum("pic,pi->c", Jc, omr_s)
    # edge blocks from weighted moments of v
    omv = om[..., None] * v
    S0 = om.sum(1)  # (m,)
    S1 = omv.sum(1)  # (m, 3)
    S2 = omv.transpose(1, 2) @ v  # (m, 3, 3) sum w v v^T
    trS2 = torch.diagonal(S2, dim1=1, dim2=2).sum(-1)
    H_ee = torch.zeros(m, 7, 7, dtype=dt, device=dev)
    H_ee[:, :3, :3] = trS2[:, None, None] * eye - S2
    H_ee[:, :3, 4:] = skew(S1)
    H_ee[:, 4:, :3] = skew(S1).transpose(1, 2)
    H_ee[:, 3, 3] = trS2
    H_ee[:, 3, 4:] = S1
    H_ee[:, 4:, 3] = S1
    H_ee[:, 4:, 4:] = S0[:, None, None] * eye
    g_e = torch.cat([torch.cross(omr, v, dim=-1).sum(1), -(omr * v).sum((1, 2))[:, None], -omr.sum(1)], 1)
    # camera-edge blocks: for a camera column field b, J_b^T J_e = [b x v, -b.v, -b]
    Jflat = Jc.reshape(P, 3 * nc)
    Svb = (omv.transpose(1, 2) @ Jflat).reshape(m, 3, 3, nc)  # [m, i, j, c] = sum w v_i b_j
    Sb = (om @ Jflat).reshape(m, 3, nc)  # [m, j, c] = sum w b_j
    cross = torch.stack([Svb[:, 2, 1] - Svb[:, 1, 2], Svb[:, 0, 2] - Svb[:, 2, 0], Svb[:, 1, 0] - Svb[:, 0, 1]], 1)
    bv = torch.diagonal(Svb, dim1=1, dim2=2).sum(-1)  # (m, nc)
    H_ce = torch.cat([cross.transpose(1, 2), -bv[..., None], -Sb.transpose(1, 2)], 2)  # (m, nc, 7)
    h_ed = torch.cat([torch.cross(a[None].expand(m, P, 3), v, dim=-1), -(v * a).sum(-1, keepdim=True),
                      -a[None].expand(m, P, 3)], -1) * om[..., None]  # (m, P, 7)
    if opts.dist == "l1" and beta > 0:
        # The Hessian of w||r|| is (w/||r||)(I - rr^T/||r||^2): IRLS's isotropic weight overstates
        # the curvature along r, which makes it converge slowly. Remove a share beta of it
        # (beta < 1 keeps the model positive definite): rank-1 terms u u^T with u = J^T r_hat.
        rh = r / n.clamp_min(eps)[..., None]
        ob = om * beta
        u_d = (a[None] * rh).sum(-1)  # (m, P)
        u_c = torch.einsum("pic,mpi->mpc", Jc, rh)  # (m, P, nc)
        u_e = torch.cat([torch.cross(rh, v, dim=-1), -(v * rh).sum(-1, keepdim=True), -rh], -1)  # (m, P, 7)
        obu_d = ob * u_d
        h_dd = h_dd - (obu_d * u_d).sum(0)
        h_cd = h_cd - (obu_d[..., None] * u_c).sum(0)
        h_ed = h_ed - obu_d[..., None] * u_e
        obu_c = ob[..., None] * u_c
        H_cc = H_cc - torch.einsum("mpc,mpd->cd", obu_c, u_c)
        H_ce = H_ce - obu_c.transpose(1, 2) @ u_e
        H_ee = H_ee - (ob[..., None] * u_e).transpose(1, 2) @ u_e
    nl = nc + 7 * m
    H = torch.zeros(nl, nl, dtype=dt, device=dev)
    H[:nc, :nc] = H_cc
    Hce = H_ce.permute(1, 0, 2).reshape(nc, 7 * m)
    H[:nc, nc:] = Hce
    H[nc:, :nc] = Hce.T
    H[nc:, nc:] = torch.block_diag(*H_ee)
    g = torch.cat([g_c, g_e.reshape(-1)])
    M = torch.cat([h_cd, h_ed.permute(1, 0, 2).reshape(P, 7 * m)], 1)
    idx = torch.cat([cam_offset + k * nc + torch.arange(nc, device=dev),
                     (edge_offset + 7 * e[:, None] + torch.arange(7, device=dev)[None]).reshape(-1)])
    return Linearised(idx, H, g, M, h_dd, g_d)


def assemble(lins: list[Linearised], lay: Layout) -> tuple[torch.Tensor, torch.Tensor]:
    dt, dev = torch.float64, lay.free_idx.device
    H_D = torch.zeros(lay.n_par, lay.n_par, dtype=dt, device=dev)
    g_D = torch.zeros(lay.n_par, dtype=dt, device=dev)
    for L in lins:
        H_D[L.idx[:, None], L.idx[None, :]] += L.H
        g_D[L.idx] += L.g
    return H_D, g_D


def reduced_step(lins: list[Linearised], H_D: torch.Tensor, g_D: torch.Tensor | None, lay: Layout,
                 mu: float, g_override: torch.Tensor | None = None) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Solve the damped, depth-eliminated system with the scale constraint.

    Returns the full parameter step (zeros at fixed parameters) and the damped h_dd per view.
    With `g_override` the reduced gradient is taken as given (exact depths: no Schur term)."""
    dt, dev = torch.float64, H_D.device
    diag = torch.diagonal(H_D)
    H = H_D.clone()
    H.diagonal().add_(mu * diag.clamp_min(1e-12 * float(diag.max())))
    g = g_D.clone() if g_override is None else g_override.clone()
    hdds = []
    for L in lins:
        hdd = L.h_dd * (1 + mu) + 1e-300
        hdds.append(hdd)
        Mw = L.M / hdd[:, None]
        H[L.idx[:, None], L.idx[None, :]] -= L.M.T @ Mw
        if g_override is None:
            g[L.idx] -= Mw.T @ L.g_d
    fi = lay.free_idx
    nf = fi.numel()
    K = torch.zeros(nf + 1, nf + 1, dtype=dt, device=dev)
    K[:nf, :nf] = H[fi[:, None], fi[None, :]]
    K[:nf, nf] = lay.scale_row
    K[nf, :nf] = lay.scale_row
    rhs = torch.cat([-g[fi], torch.zeros(1, dtype=dt, device=dev)])
    try:
        sol = torch.linalg.solve(K, rhs)
    except RuntimeError:
        sol = torch.linalg.lstsq(K, rhs[:, None]).solution[:, 0]
    delta = torch.zeros(lay.n_par, dtype=dt, device=dev)
    delta[fi] = sol[:nf]
    return delta, hdds


def lm_optimise(prob: Problem, state: State, views: list[ViewSamples], lay: Layout,
                opts: AlignOptions) -> tuple[State, dict[str, Any], float]:
    """LM on the pixel samples; returns (state, info, the radial-correction share in use)."""
    nc, edge_offset = lay.nc, lay.edge_offset
    depth_scale = float(torch.cat([torch.exp(vs.lam) for vs in views]).median())
    eps = 1e-9 * depth_scale
    loss, lams = fuse_samples(state, views, opts)
    for vs, lam in zip(views, lams):
        vs.lam = lam
    history = [loss]
    mu = 1e-4
    # The radial correction suits the tail, where residuals are noise; far from the optimum
    # (residuals still systematically reducible) plain IRLS is better, so beta starts at 0, is
    # switched on once progress slows down, and halved (then dropped) after a rejected step.
    beta, beta_max = 0.0, IRLS_RADIAL_CORRECTION
    t0 = time.perf_counter()
    it = 0
    converged = False
    n_rejected = 0
    for it in range(1, opts.max_iters + 1):
        lins = [linearise_view(state, vs, nc, opts, eps, 0, edge_offset, beta) for vs in views]
        H_D, g_D = assemble(lins, lay)
        accepted = retry = False
        for _ in range(8):
            delta, _ = reduced_step(lins, H_D, g_D, lay, mu)
            # variable projection: the trial's depths are re-solved exactly (the Schur step's
            # depth update is only used through the reduced system)
            trial = apply_delta(state, delta, nc, edge_offset, opts)
            new_loss, new_lams = fuse_samples(trial, views, opts)
            if math.isfinite(new_loss) and new_loss < loss:
                accepted = True
                rel = (loss - new_loss) / max(loss, 1e-300)
                step = step_size(delta, nc, edge_offset, depth_scale, state)
                state, loss = trial, new_loss
                for vs, lam in zip(views, new_lams):
                    vs.lam = lam
                mu = max(mu / 3.0, 1e-10)
                break
            mu *= 6.0
            n_rejected += 1
            if beta > 0:  # the corrected model misled the step: fall back towards plain IRLS
                beta_max = beta = beta * 0.5 if beta > 0.1 else 0.0
                mu /= 6.0
                retry = True
                break
        if retry:
            continue
        if accepted and rel < SLOW_PROGRESS:
            beta = beta_max
        history.append(loss)
        log = logger.info if opts.verbose else logger.debug
        log("LM iteration %d: loss %.6g, mu %.2g", it, loss, mu)
        if not accepted or rel < opts.tol or step < opts.step_tol:
            converged = True
            break
    info = {
        "method": "levenberg-marquardt (IRLS for l1), depths by Schur complement + exact re-solve",
        "iterations": it,
        "rejected_steps": n_rejected,
        "converged": converged,
        "time_s": time.perf_counter() - t0,
        "sample_loss_history": history,
        "n_parameters_reduced": int(lay.free_idx.numel()),
        "n_depth_parameters": int(sum(vs.lam.numel() for vs in views)),
    }
    return state, info, beta_max


def refine_full_resolution(prob: Problem, state: State, views: list[ViewSamples], lay: Layout,
                           beta: float, full_coverage: bool,
                           opts: AlignOptions) -> tuple[State, list[torch.Tensor], float, dict]:
    """Close the gap between the sample optimum and the full-resolution optimum: quasi-Newton
    steps with the exact full-resolution gradient (depths solved exactly, so the gradient needs
    no depth term) and the reduced Hessian of the samples (which stand for the full image).
    Each sweep solves every pixel's depth and accumulates the gradient in the same pass."""
    t0 = time.perf_counter()
    want_grad = opts.refine_passes > 0 and not full_coverage  # samples = every pixel: no gap

    def sweep(st: State, ts: list[torch.Tensor] | None, need_grad: bool = True):
        g = torch.zeros(lay.n_par, dtype=torch.float64, device=prob.device) if want_grad and need_grad else None
        iters = opts.fusion_iters if ts is None else 2  # warm start from the previous sweep
        out = [fuse_depth(prob, st, k, opts, None if ts is None else ts[k], iters, g, lay)
               for k in range(prob.n_views)]
        return [o[0] for o in out], [o[1] for o in out], sum(o[2] for o in out), g

    depths, ts, loss, g = sweep(state, None)
    history = [loss]
    passes = 0
    if want_grad:
        depth_scale = float(torch.cat([torch.exp(vs.lam) for vs in views]).median())
        lins = [linearise_view(state, vs, lay.nc, opts, 1e-9 * depth_scale, 0, lay.edge_offset, beta)
                for vs in views]
        H_D, _ = assemble(lins, lay)
        mu = 1e-6
        for passes in range(1, opts.refine_passes + 1):
            accepted = False
            for _ in range(3):
                delta, _ = reduced_step(lins, H_D, None, lay, mu, g_override=g)
                trial = apply_delta(state, delta, lay.nc, lay.edge_offset, opts)
                t_depths, t_ts, t_loss, t_g = sweep(trial, ts, need_grad=passes < opts.refine_passes)
                if math.isfinite(t_loss) and t_loss < loss:
                    rel = (loss - t_loss) / loss
                    state, depths, ts, loss, g = trial, t_depths, t_ts, t_loss, t_g
                    accepted = True
                    break
                mu = max(mu * 10, 1e-3)
            history.append(loss)
            if not accepted or rel < opts.tol:
                break
    return state, depths, loss, {"passes": passes, "loss_history": history, "time_s": time.perf_counter() - t0}


def step_size(delta: torch.Tensor, nc: int, edge_offset: int, depth_scale: float, state: State) -> float:
    """Largest parameter change of an LM step in relative units: radians, log-scale and
    log-focal changes, translations / median depth, principal-point shifts / focal."""
    V = state.R.shape[0]
    dc = delta[:edge_offset].reshape(V, nc).abs()
    de = delta[edge_offset:].reshape(-1, 7).abs()
    parts = [dc[:, :3].max(), dc[:, 3:6].max() / depth_scale, de[:, :4].max(), de[:, 4:].max() / depth_scale]
    if nc > 6:
        extra = dc[:, 6:]
        if nc in (7, 9):
            parts.append(extra[:, 0].max())
        if nc >= 8:
            parts.append((extra[:, -2:] / state.intr[:, :1]).max())
    return float(torch.stack(parts).max())


def apply_delta(state: State, delta: torch.Tensor, nc: int, edge_offset: int, opts: AlignOptions) -> State:
    V = state.R.shape[0]
    dc = delta[:edge_offset].reshape(V, nc)
    de = delta[edge_offset:].reshape(-1, 7)
    new = state.clone()
    new.R = so3_exp(dc[:, :3]) @ state.R
    new.C = state.C + dc[:, 3:6]
    col = 6
    if opts.optimize_focal:
        new.intr[:, :2] = state.intr[:, :2] * torch.exp(dc[:, col : col + 1])
        col += 1
    if opts.optimize_pp:
        new.intr[:, 2:4] = state.intr[:, 2:4] + dc[:, col : col + 2]
    new.Q = so3_exp(de[:, :3]) @ state.Q
    new.s = state.s + de[:, 3]
    new.tau = state.tau + de[:, 4:7]
    return new
