"""DUSt3R's Adam schedule on every pixel (quaternion + signed-log1p parametrisation): the baseline
optimiser of the global alignment."""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import torch

from recon.align.options import AlignOptions
from recon.align.problem import Problem, Side, State
from recon.align.rotations import quat_to_rot, rot_to_quat, signed_expm1, signed_log1p

logger = logging.getLogger(__name__)


def adam_optimise(prob: Problem, state: State, depths: list[torch.Tensor], base_scale: float,
                  opts: AlignOptions) -> tuple[State, list[torch.Tensor], dict[str, Any]]:
    dev, f32 = prob.device, torch.float32
    V = prob.n_views
    log_depth = [torch.nn.Parameter(torch.log(d.clamp_min(1e-6)).to(f32)) for d in depths]
    im_q = torch.nn.Parameter(torch.tensor(rot_to_quat(state.R.cpu().numpy()), dtype=f32, device=dev))
    im_t = torch.nn.Parameter(signed_log1p(state.C.to(f32)))
    pw_q = torch.nn.Parameter(torch.tensor(rot_to_quat(state.Q.cpu().numpy()), dtype=f32, device=dev))
    pw_t = torch.nn.Parameter(signed_log1p(state.tau.to(f32)))
    pw_s = torch.nn.Parameter(state.s.to(f32).clone())
    params = [*log_depth, im_q, im_t, pw_q, pw_t, pw_s]
    focal_p = pp_p = None
    if opts.optimize_focal:
        focal_p = torch.nn.Parameter(torch.zeros(V, dtype=f32, device=dev))  # 20 * log(multiplier)
        params.append(focal_p)
    if opts.optimize_pp:
        pp_p = torch.nn.Parameter(torch.zeros(V, 2, dtype=f32, device=dev))  # pp = pp0 + 10 * param
        params.append(pp_p)
    intr0 = state.intr.to(f32)
    u_v = []
    for cam in prob.intrinsics:
        vv, uu = torch.meshgrid(torch.arange(cam.height, device=dev, dtype=f32),
                                torch.arange(cam.width, device=dev, dtype=f32), indexing="ij")
        u_v.append((uu.reshape(-1), vv.reshape(-1)))
    # pair sides stacked per image size, as DUSt3R stacks its edges: (S, HW, 3) points, (S, HW) weights
    groups: dict[tuple[int, int], list[Side]] = {}
    for s in prob.sides:
        cam = prob.intrinsics[s.view]
        groups.setdefault((cam.height, cam.width), []).append(s)
    stacks = []
    for (h, w_), members in groups.items():
        views_g = sorted({s.view for s in members})
        local = {v: n for n, v in enumerate(views_g)}
        stacks.append((
            views_g,
            torch.tensor([local[s.view] for s in members], device=dev),
            torch.tensor([s.edge for s in members], device=dev),
            torch.stack([s.points for s in members]),  # (S, 3, HW)
            torch.stack([s.weight * s.norm for s in members]).to(f32),
        ))
    optim = torch.optim.Adam(params, lr=opts.adam_lr, betas=(0.9, 0.9))

    def current(with_grad: bool = True):
        intr = intr0.clone()
        if focal_p is not None:
            intr = torch.cat([intr[:, :2] * torch.exp(focal_p / 20.0)[:, None], intr[:, 2:]], 1)
        if pp_p is not None:
            intr = torch.cat([intr[:, :2], intr[:, 2:] + 10.0 * pp_p], 1)
        R = quat_to_rot(im_q)
        C = signed_expm1(im_t)
        sig = torch.exp(pw_s - pw_s.mean() + math.log(base_scale))
        Q = quat_to_rot(pw_q)
        tau = signed_expm1(pw_t)
        return intr, R, C, sig, Q, tau

    t0 = time.perf_counter()
    history = []
    n_it = opts.adam_iters
    for it in range(n_it):
        frac = it / max(n_it, 1)
        if opts.adam_schedule == "cosine":
            lr = opts.adam_lr_min + 0.5 * (opts.adam_lr - opts.adam_lr_min) * (1 + math.cos(math.pi * frac))
        else:
            lr = opts.adam_lr + (opts.adam_lr_min - opts.adam_lr) * frac
        for gr in optim.param_groups:
            gr["lr"] = lr
        optim.zero_grad()
        intr, R, C, sig, Q, tau = current()
        loss = 0.0
        for views_g, vidx, eidx, X, w in stacks:
            world = []
            for k in views_g:
                u, v = u_v[k]
                fx, fy, cx, cy = intr[k].unbind(-1)
                ray = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], -1)
                world.append(R[k] @ (torch.exp(log_depth[k]).reshape(-1, 1) * ray).T + C[k][:, None])
            world = torch.stack(world)  # (V_g, 3, HW)
            Y = torch.baddbmm(tau[eidx][:, :, None], sig[eidx, None, None] * Q[eidx], X)  # (S, 3, HW)
            diff = world[vidx] - Y
            n = (diff * diff).sum(1).sqrt()
            loss = loss + (w * (n if opts.dist == "l1" else n * n)).sum()
        loss.backward()
        optim.step()
        history.append(float(loss.detach()))
        if opts.verbose and it % 50 == 0:
            logger.info("Adam iteration %d: loss %.6g (lr %.2g)", it, float(loss), lr)
    with torch.no_grad():
        intr, R, C, sig, Q, tau = current()
        new = State(R.to(torch.float64), C.to(torch.float64), intr.to(torch.float64), Q.to(torch.float64),
                    torch.log(sig).to(torch.float64), tau.to(torch.float64))
        out_depths = [torch.exp(ld).reshape(-1).detach() for ld in log_depth]
    info = {"method": "adam (DUSt3R schedule)", "iterations": n_it, "time_s": time.perf_counter() - t0,
            "loss_history": history[:: max(1, n_it // 30)] + history[-1:]}
    return new, out_depths, info
