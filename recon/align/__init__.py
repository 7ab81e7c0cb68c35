"""Global alignment of pairwise pointmaps into one scene, with FIXED intrinsics by default.

Unknowns: per-view camera-to-world pose (R_k, C_k), per-view per-pixel log-depth, and per-edge
similarity S_e = (sigma_e, Q_e, tau_e) mapping pair e's frame (camera i's frame, pair scale) to
the world. A view's world point at pixel (u, v) is  X_k(u, v) = R_k (d * K_k^-1 [u, v, 1]) + C_k
with the given K_k (fx, fy, cx, cy; OpenCV pixels), so the intrinsics are used exactly.

Objective (DUSt3R's, `dust3r/cloud_opt/optimizer.py`): for every directed edge e = (i, j)
    L = sum_e sum_p w_i ||X_i(p) - S_e P_i^e(p)|| / A_i  +  sum_e sum_p w_j ||X_j(p) - S_e P_j^e(p)|| / A_j
with P_i^e = pair.points_i_in_i, P_j^e = pair.points_j_in_i, w = conf_transform(conf) on valid
pixels ("log": log(conf) for conf > 1, else 0 - DUSt3R's convention of confidences >= 1),
A_i = sum over edges of the pixel area (H*W) of the edge's i-view (likewise A_j), distance
"l1" = Euclidean norm, "l2" = squared norm. Collapse is prevented as in DUSt3R by pinning the
geometric mean of the edge scales sigma_e to `base_scale` (0.5 as DUSt3R; 1.0 when every pair
is metric, which keeps the scene in metres).

Pipeline of `global_align`:
1. Weights, usable edges (>= min_valid_points weighted points on both sides), connected
   components; the largest component is reconstructed, the other views go to Scene.skipped
   (never an endless loop on a disconnected graph).
2. Initialisation (on the optimisation's pixel samples) over a maximum spanning tree of pair
   scores (PairPrediction.score), grown from the strongest edge: a new view n next to a placed
   view p is placed by robust (RANSAC) Umeyama of p's points in the pair onto p's placed world
   points, then n's pose comes from the pair's cam_j_to_cam_i when the pair is (p, n) and has
   one, else from PnP (OpenCV SQPnP + RANSAC + LM) with n's fixed intrinsics, else (free
   intrinsics, pair (n, p)) from the similarity itself (the pair frame is camera n's frame).
   Every edge similarity is then fitted by RANSAC Umeyama (recon.procrustes), the world is
   moved into the anchor camera's frame and scaled so that the edge scales' geometric mean is
   base_scale.
3. Optimiser "lm" (default): Levenberg-Marquardt on the objective at a subsample of pixels (a
   regular grid of about `samples_per_view` pixels that carry a prediction per view; every
   pixel for small images), analytic Jacobians, "l1" by iteratively reweighted least squares
   (weights w/||r||; once progress slows, 80 % of the along-residual curvature is removed
   from the model, which makes the IRLS tail converge several times faster), the per-pixel log-depths eliminated by the Schur complement
   (the reduced system holds only the poses, focal/pp when freed and 7 parameters per edge),
   the anchor camera fixed as gauge and the sum of edge log-scales held by a Lagrange
   constraint. Variable projection: after every step each sample's depth is re-solved exactly
   (step 4's solver), so the loss the LM accepts is min over depths. Stops when the relative
   loss decrease < tol, the largest step < step_tol, or after max_iters. Then (when the
   samples are not every pixel) `refine_passes` full-resolution passes close the gap between
   the sample optimum and the full-image optimum: every pixel's depth is solved exactly, the
   exact full-resolution gradient over poses/edges is accumulated in the same sweep (no depth
   term, the depths being optimal), and a step is taken with the samples' reduced Hessian.
   Optimiser "adam": DUSt3R's schedule (Adam, betas (0.9, 0.9), lr 0.01 cosine to 1e-6, 300
   iterations, quaternion + signed-log1p parametrisation, every pixel's log-depth) from the
   same initialisation, as the baseline.
4. Dense depth (lm): with poses and edge similarities fixed, each pixel's depth minimises its
   own terms of L exactly: the pixel's predictions from all edges, mapped into the camera,
   are points at ray coordinate A_m and distance sqrt(B2_m) from the ray; the convex 1-D
   problem min_t sum_m w_m sqrt((t - A_m)^2 + B2_m) is solved from the better of the weighted
   mean and median by Newton steps guarded by Weiszfeld steps (closed form for l2). This is the
   "per-pixel weighted fusion of the pairwise pointmaps". Scene.loss is then L at full
   resolution, computed by the same code for both optimisers.

Scene.conf[k] is the per-pixel maximum raw confidence over the pairs (DUSt3R's im_conf),
Scene.masks[k] = conf > min_conf and depth > 0. Scene.info holds per-edge residuals, edge
scales, optimiser history (iterations, time, losses) and the options.

Modules: `options` (AlignOptions, constants), `problem` (input checks, weights, graph component,
problem data, state, samples, parameter layout), `initialise`, `fusion` (dense per-pixel depth and the
full-resolution loss), `lm` (the LM solver), `adam` (the DUSt3R baseline), `rotations`, `entry`
(global_align). Import from `recon.align`.
"""

from recon.align.entry import global_align
from recon.align.options import IRLS_RADIAL_CORRECTION, SKIP_REASON, SLOW_PROGRESS, SMALL_PROBLEM_PIXELS, AlignOptions

__all__ = ["AlignOptions", "IRLS_RADIAL_CORRECTION", "SKIP_REASON", "SLOW_PROGRESS", "SMALL_PROBLEM_PIXELS", "global_align"]
