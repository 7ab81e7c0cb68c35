"""Registry of pairwise pointmap generators: a new generator is one module plus one `register` line.

A generator turns views at the working resolution and an ordered pair list into a
`recon.pointmaps.PointmapSet` (pairwise pointmaps in the first view's frame, confidences, and the
sparse front end the refinement reuses). Each entry declares its name, a one-line description
(printed by `--help` and in the report), what it needs, and a lazy "module:function" target with
the signature of `recon.pointmaps.compute_pointmaps`, so nothing heavy is imported until used.

needs: "depth_maps" (a metric depth map per view), "weights" (a checkpoint, see `weights_option`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable


@dataclass(frozen=True)
class PointmapGenerator:
    """One registered generator."""

    name: str
    description: str
    target: str  # "module:function"
    needs: tuple[str, ...] = ()
    weights_option: str | None = None  # the ReconOptions field that holds its checkpoint
    weights_hint: str = ""  # what to download, for the error when it is missing
    fixed_kwargs: tuple[tuple[str, Any], ...] = ()  # keyword arguments the target always gets

    def load(self) -> Callable[..., Any]:
        module, _, func = self.target.partition(":")
        return getattr(importlib.import_module(module), func)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description, "needs": list(self.needs)}


_REGISTRY: dict[str, PointmapGenerator] = {}


def register(name: str, description: str, target: str, needs: tuple[str, ...] = (),
             weights_option: str | None = None, weights_hint: str = "",
             fixed_kwargs: dict[str, Any] | None = None) -> PointmapGenerator:
    """Add a generator (a later registration of the same name replaces the earlier one).
    fixed_kwargs: keyword arguments the target always gets (e.g. which method of a shared target)."""
    gen = PointmapGenerator(name, description, target, tuple(needs), weights_option, weights_hint,
                            tuple(sorted((fixed_kwargs or {}).items())))
    _REGISTRY[name] = gen
    return gen


def get(name: str) -> PointmapGenerator:
    """The generator called `name`; ValueError listing the registered ones otherwise."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown pointmap generator {name!r}; choose one of {', '.join(_REGISTRY)}") from None


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def help_text() -> str:
    """One line per generator, for `--help`."""
    return "; ".join(f"{g.name}: {g.description}" for g in _REGISTRY.values())


register("stereo", "feature matching + two-view geometry with the fixed intrinsics + dense rectified stereo "
         "(weight-free default)", "recon.pointmaps:compute_pointmaps", fixed_kwargs={"method": "stereo"})
register("depth", "given or estimated metric depth per view, related by the verified two-view geometry",
         "recon.pointmaps:compute_pointmaps", needs=("depth_maps",), fixed_kwargs={"method": "depth"})
register("dust3r", "DUSt3R network pointmaps (needs the released checkpoint, --dust3r-weights)",
         "recon.pointmaps_dust3r:dust3r_pointmaps", needs=("weights",), weights_option="dust3r_weights",
         weights_hint="the released DUSt3R_ViTLarge_BaseDecoder_512_dpt.pth from naver/dust3r, a local file")
