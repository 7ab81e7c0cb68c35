"""Registry of calibration methods: a new cue is one module plus one `register` line.

Each method declares its name, a one-line description (printed by `calibrate --help`,
`run_sparse_recon --help` and the report), what it needs, and a lazy "module:function" target
`estimate(request: CalibrationRequest) -> list[Estimate | None]` (one entry per image; None when
the method has nothing to say about that image, an Estimate with `intrinsics=None` when it ran
and failed, with the reason in `note`). Nothing is imported until a method runs.

needs: "metadata" (EXIF tags), "two_views" (at least two overlapping images), "pattern" (a
calibration board in the images), "weights" (a checkpoint folder; `weights_env` names the
environment variable that may give it).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable

from calib.camera import Intrinsics


def base_source(source: str) -> str:
    """The method a view's intrinsics came from, without what the reconstruction did to them
    since ("multiview+refined" -> "multiview"; "prior", "given ..." unchanged)."""
    return str(source).split("+")[0]


def is_given_source(source: str) -> bool:
    """Whether a view's intrinsics were given (a file, ground truth) rather than estimated."""
    return base_source(source).startswith(("given", "file"))


class CalibrationError(ValueError):
    """A calibration method cannot run with the given input or options (also `calib.auto.CalibrationError`)."""


@dataclass
class Estimate:
    """One method's answer for one image: intrinsics in the image's own pixel frame (OpenCV
    convention) or None when it failed (the reason in `note`), and a confidence in [0, 1]."""

    intrinsics: Intrinsics | None
    confidence: float
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"intrinsics": None if self.intrinsics is None else self.intrinsics.to_dict(),
                "confidence": float(self.confidence), "note": self.note}


@dataclass
class CalibrationRequest:
    """What a method gets: the images (paths, `calib.image_io.LoadedImage`s or arrays), their
    display names and (width, height) as read (EXIF orientation applied), intrinsics already
    known by image index (anchors), and the options of the call (max_side, weights, ...)."""

    inputs: list[Any]
    names: list[str]
    sizes: list[tuple[int, int]]
    known: dict[int, Intrinsics] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.inputs)


@dataclass(frozen=True)
class CalibrationMethod:
    """One registered method."""

    name: str
    description: str
    target: str  # "module:function"
    needs: tuple[str, ...] = ()
    weights_env: str | None = None

    def load(self) -> Callable[[CalibrationRequest], list[Estimate | None]]:
        """The estimator function; a method whose module is missing (an optional part not
        installed) raises CalibrationError saying so."""
        module, _, func = self.target.partition(":")
        try:
            return getattr(importlib.import_module(module), func)
        except (ImportError, AttributeError) as exc:
            raise CalibrationError(f"calibration method {self.name!r} is not available in this installation ({exc})") from None

    def estimate(self, request: CalibrationRequest) -> list[Estimate | None]:
        out = list(self.load()(request))
        if len(out) != len(request):
            raise RuntimeError(f"calibration method {self.name} returned {len(out)} estimates for {len(request)} images")
        return out

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description, "needs": list(self.needs)}


_REGISTRY: dict[str, CalibrationMethod] = {}


def register(name: str, description: str, target: str, needs: tuple[str, ...] = (),
             weights_env: str | None = None) -> CalibrationMethod:
    """Add a method (a later registration of the same name replaces the earlier one)."""
    method = CalibrationMethod(name, description, target, tuple(needs), weights_env)
    _REGISTRY[name] = method
    return method


def get(name: str) -> CalibrationMethod:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown calibration method {name!r}; choose from auto, {', '.join(_REGISTRY)}") from None


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def help_text() -> str:
    """One line per method, for `--help`."""
    return "; ".join(f"{m.name}: {m.description}" for m in _REGISTRY.values())


register("file", "intrinsics given in an intrinsics.json (or `known=`), rescaled to the image size",
         "calib.estimators:estimate_file")
register("exif", "focal length from EXIF (focal-plane resolution or the 35 mm equivalent), centred principal point",
         "calib.estimators:estimate_exif", needs=("metadata",))
register("dmcalib", "DM-Calib diffusion calibrator (needs its released weights and a Stable Diffusion 2.1 base)",
         "calib.dmcalib:estimate_dmcalib", needs=("weights",), weights_env="DMCALIB_WEIGHTS")
register("multiview", "self-calibration from feature tracks over overlapping images (bundle adjustment)",
         "calib.estimators:estimate_multiview", needs=("two_views",))
register("vanishing", "vanishing points of orthogonal scene directions (man-made scenes)",
         "calib.estimators:estimate_vanishing")
register("pattern", "OpenCV chessboard / ChArUco calibration, one camera for the whole set",
         "calib.estimators:estimate_pattern", needs=("pattern",))
register("prior", "a field-of-view guess (60 deg across the long side); always flagged as a guess",
         "calib.estimators:estimate_prior")
