"""The main job's inputs: its options (`ReconOptions`, the command-line options of
`run_sparse_recon`) and the views it reconstructs (`InputView`). Both are re-exported by
`recon.pipeline`, their public home; they live here so that the pipeline's stage modules
(`recon.refinement_stage`) can use them without importing the pipeline."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calib.camera import Intrinsics


@dataclass
class ReconOptions:
    """Settings of one reconstruction (the command-line options of `run_sparse_recon`)."""

    calib_method: str = "auto"
    intrinsics_file: Path | None = None
    pointmaps: str = "stereo"
    depth_dir: Path | None = None
    graph: str = "auto"
    mesh: str = "bini"
    max_side: int = 1024
    align_side: int = 512
    optimize_focal: bool = False
    refine: bool = True
    align_iters: int | None = None  # None: 10 with refinement (it only initialises the BA), else 60
    device: str = "cpu"
    torch_threads: int | None = 1  # intra-op threads of the alignment; None = torch's default
    progress: bool = True
    seed: int = 0
    dust3r_weights: Path | None = None  # --pointmaps dust3r: the released checkpoint
    dmcalib_weights: Path | None = None  # DM-Calib checkpoints (calibration; depth with depth_source="dmcalib")
    dmcalib_base: Path | None = None  # the Stable Diffusion 2.1 base folder DM-Calib needs
    depth_source: str | None = None  # --pointmaps depth: "dmcalib" or None (depth_dir gives files)
    depth_domain: str = "outdoor"  # DM-Calib depth range: indoor (50 m), outdoor (150 m), object (10 m)
    dtype: str = "float32"  # learned modules on CUDA: float16 / bfloat16
    select_intrinsics: bool = True  # free a cue the tracks reject (recon.model_selection); False = hold it
    self_calibration: bool = True  # compare with a self-calibrated reconstruction (recon.self_calibration)

    def to_json(self) -> dict[str, Any]:
        """Every option; the learned modules' ones only where they are set."""
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in self.__dict__.items()
                if not (k in _LEARNED_OPTIONS and v == _LEARNED_OPTIONS[k])}


#: options of the learned modules and their defaults (left out of the report when unset)
_LEARNED_OPTIONS = {"dust3r_weights": None, "dmcalib_weights": None, "dmcalib_base": None, "depth_source": None,
                    "depth_domain": "outdoor", "dtype": "float32"}


@dataclass
class InputView:
    """A readable input image (full resolution) with its intrinsics, their source and confidence."""

    name: str
    path: Path | None
    rgb: np.ndarray
    intrinsics: Intrinsics | None = None
    source: str = ""
    confidence: float = float("nan")
    depth: np.ndarray | None = None
    candidates: dict[str, Any] = field(default_factory=dict)  # every estimator's result (CalibrationResult)
    notes: list[str] = field(default_factory=list)  # the calibration's notes (why this source, this confidence)
