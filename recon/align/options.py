"""Options of the global alignment (`AlignOptions`) and the constants the solver uses."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

SKIP_REASON = "not connected to the largest component of the view graph"
_DISTS = ("l1", "l2")
_CONF_TRANSFORMS = ("log", "id", "sqrt", "m1")
_OPTIMIZERS = ("lm", "adam")
#: Share of the along-residual curvature removed from the IRLS model for "l1" (see linearise_view).
IRLS_RADIAL_CORRECTION = 0.8
#: Relative loss decrease per LM iteration below which the radial correction is switched on.
SLOW_PROGRESS = 1e-2
#: Below this many pair-side pixels in all, torch runs single-threaded (threads cost more than they gain).
SMALL_PROBLEM_PIXELS = 2_000_000


@dataclass
class AlignOptions:
    """Options of `global_align` (see the module docstring for the method)."""

    optimize_focal: bool = False  # free one focal multiplier per view (fx, fy scaled together)
    optimize_pp: bool = False  # free the principal point (cx, cy) per view
    dist: str = "l1"  # "l1" (Euclidean norm) | "l2" (squared norm)
    conf_transform: str = "log"  # "log" | "id" | "sqrt" | "m1"
    min_conf: float = 3.0  # Scene.masks: raw confidence threshold (DUSt3R's min_conf_thr)
    max_iters: int = 60  # LM iterations
    tol: float = 1e-7  # LM stops when an accepted step lowers the loss by less than tol (relative)
    step_tol: float = 1e-8  # ... or when its largest parameter change is below this (see step_size)
    device: str = "cpu"
    verbose: bool = False
    optimizer: str = "lm"  # "lm" | "adam" (DUSt3R's baseline schedule)
    samples_per_view: int = 4096  # LM pixel samples per view (grid stride chosen so); 0 = every pixel
    base_scale: float | None = None  # pinned geometric mean of edge scales; None: 1.0 if metric else 0.5
    min_valid_points: int = 16  # an edge needs this many weighted points on both sides
    focal_init: str = "pointmap"  # optimize_focal: "pointmap" (Weiszfeld, as DUSt3R) | "given"
    fusion_iters: int = 5  # Newton/Weiszfeld iterations of the per-pixel depth solve (2 when warm-started)
    adam_iters: int = 300
    adam_lr: float = 0.01
    adam_lr_min: float = 1e-6
    adam_schedule: str = "cosine"  # "cosine" | "linear"
    seed: int = 0
    refine_passes: int = 2  # lm: full-resolution quasi-Newton passes after the sampled LM (0 = off)
    num_threads: int | None = None  # torch CPU threads during the call; None: 1 for small problems, else as set

    def validate(self) -> "AlignOptions":
        if self.dist not in _DISTS:
            raise ValueError(f"dist must be one of {_DISTS}, got {self.dist!r}")
        if self.conf_transform not in _CONF_TRANSFORMS:
            raise ValueError(f"conf_transform must be one of {_CONF_TRANSFORMS}, got {self.conf_transform!r}")
        if self.optimizer not in _OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {_OPTIMIZERS}, got {self.optimizer!r}")
        if self.focal_init not in ("pointmap", "given"):
            raise ValueError(f"focal_init must be 'pointmap' or 'given', got {self.focal_init!r}")
        if self.adam_schedule not in ("cosine", "linear"):
            raise ValueError(f"adam_schedule must be 'cosine' or 'linear', got {self.adam_schedule!r}")
        if self.max_iters < 0 or self.adam_iters < 0:
            raise ValueError("iteration counts must be >= 0")
        if self.base_scale is not None and not self.base_scale > 0:
            raise ValueError(f"base_scale must be positive, got {self.base_scale}")
        if self.min_valid_points < 3:
            raise ValueError("min_valid_points must be >= 3")
        return self

    def to_json(self) -> dict[str, Any]:
        return asdict(self)
