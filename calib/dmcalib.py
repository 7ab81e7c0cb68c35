"""DM-Calib: single-image intrinsics from a diffusion-generated Camera Image (inference).

Runs the released calibration model the way the reference does (`../shared/reference/dmcalib.md`):
1. the RGB image is resized so that its long side is `processing_res` (768; factor
   f = min(R/W, R/H), size (int(W·f), int(H·f)), PIL bicubic on 8-bit data, then the reference's
   `_shapes` bilinear step to make the long side exactly R) and letterboxed to R x R (padding 0,
   centred: top = (R - h) // 2, left = (R - w) // 2), then mapped to [-1, 1];
2. image latent = VAE encoder mean x 0.18215; conditioning = the empty prompt's text embedding
   (BOS + EOS, no padding), no classifier-free guidance;
3. DDIM (the base's scheduler config, v-prediction, eta = 0) for `steps` steps from N(0, 1) noise
   [ensemble, 4, R/8, R/8]; the UNet input is [scheduled noisy latent (4 ch), image latent (4 ch)];
4. each member is decoded, mapped (x/2 + 0.5) clamped to [0, 1] and quantised to 8 bits
   (round(255·x) / 255, as the reference's PIL round-trip); the Camera Image is their plain mean;
5. K is fitted by `calib.camera_image.decode` on the unpadded region and mapped back to the
   ORIGINAL image size (full-image resize: c' = s (c + 0.5) - 0.5, f' = s f, per axis).

Conventions: intrinsics in the project's OpenCV convention (pixel centres at integer coordinates).
The reference's -0.5 px principal-point bias (it fits integer indices against rays built at +0.5)
is NOT reproduced: `decode` is unbiased. Noise is drawn from a CPU `torch.Generator(seed)` per image
(device-independent; the reference draws on the model's device), so pass `latents` to replay
another implementation's noise exactly.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calib.camera import Intrinsics
from calib.camera_image import DEFAULT_RANGES, AngleRanges, FitReport, decode, from_unit

if TYPE_CHECKING:
    import torch

logger = logging.getLogger(__name__)

__all__ = [
    "IMAGE_LATENT_SCALE",
    "PROCESSING_RES",
    "DMCalib",
    "DMCalibResult",
    "confidence_from_spread",
    "estimate_dmcalib",
    "letterbox_geometry",
    "preprocess",
]

#: The reference's processing resolution (square, letterboxed).
PROCESSING_RES = 768
#: Hard-coded factor the reference applies to the image latent it concatenates.
IMAGE_LATENT_SCALE = 0.18215


@dataclass
class DMCalibResult:
    """The calibration of one image.

    intrinsics: at the ORIGINAL image size, OpenCV convention, fitted on the ensemble-mean map.
    camera_image: (3, R, R) float32 in [0, 1], mean of the members' 8-bit-quantised Camera Images
        (R = processing resolution, letterbox bands included).
    padding: (left, right, top, bottom) letterbox bands of the R x R frame, pixels.
    processing_size: (width, height) of the unpadded image inside the R x R frame.
    members: per-member intrinsics (original size); spread: population std of fx, fy, cx, cy over
        them (pixels, original size; zeros for one member). fit: decode's statistics of the mean map.
    """

    intrinsics: Intrinsics
    camera_image: np.ndarray
    padding: tuple[int, int, int, int]
    processing_size: tuple[int, int]
    members: list[Intrinsics]
    spread: dict[str, float]
    fit: FitReport | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def confidence(self) -> float:
        return confidence_from_spread(self)

    def to_json(self) -> dict[str, Any]:
        return {
            "intrinsics": self.intrinsics.to_dict(),
            "padding": list(self.padding),
            "processing_size": list(self.processing_size),
            "members": [m.to_dict() for m in self.members],
            "spread": dict(self.spread),
            "confidence": self.confidence,
            "fit": None if self.fit is None else self.fit.to_json(),
        }


def confidence_from_spread(result: DMCalibResult) -> float:
    """Confidence in [0, 0.95] from the ensemble's disagreement.

    r = max(σ_fx / fx, σ_fy / fy, 2 σ_cx / W, 2 σ_cy / H) (the e_f / e_b normalisations);
    confidence = 0.95 · fit_confidence / (1 + (r / 0.03)²): members agreeing within 3 % halve it.
    With one member the spread is unknown and the value is halved instead.
    """
    k = result.intrinsics
    s = result.spread
    fit_conf = 1.0 if result.fit is None else float(result.fit.confidence)
    if len(result.members) < 2:
        return float(min(0.95, 0.5 * 0.95 * fit_conf))
    r = max(s["fx"] / k.fx, s["fy"] / k.fy, 2.0 * s["cx"] / k.width, 2.0 * s["cy"] / k.height)
    return float(min(0.95, max(0.0, 0.95 * fit_conf / (1.0 + (r / 0.03) ** 2))))


# --- preprocessing ------------------------------------------------------------------------------
def letterbox_geometry(width: int, height: int, res: int = PROCESSING_RES) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int, int, int]]:
    """The reference's resize + pad sizes for a width x height image.

    Returns ((w1, h1) after `resize_max_res` (int truncation), (w2, h2) after the `_shapes` step
    (long side exactly `res`), padding (left, right, top, bottom)).
    """
    f = min(res / width, res / height)
    w1, h1 = int(width * f), int(height * f)
    ratio = res / h1 if 1.0 > w1 / h1 else res / w1  # network aspect 1 vs input aspect
    h2, w2 = math.ceil(h1 * ratio - 0.5), math.ceil(w1 * ratio - 0.5)
    h2, w2 = min(h2, res), min(w2, res)
    top, left = (res - h2) // 2, (res - w2) // 2
    return (w1, h1), (w2, h2), (left, res - w2 - left, top, res - h2 - top)


def preprocess(image: Any, res: int = PROCESSING_RES) -> tuple[torch.Tensor, tuple[int, int], tuple[int, int], tuple[int, int, int, int]]:
    """Image (path, LoadedImage or H x W x 3 array) -> ([1, 3, res, res] float32 in [-1, 1], original
    (W, H), processing (w, h), padding (left, right, top, bottom)); letterbox bands are -1."""
    import torch
    import torch.nn.functional as F
    from PIL import Image

    from calib.image_io import as_rgb_float, to_uint8

    rgb = as_rgb_float(image)
    height, width = rgb.shape[:2]
    (w1, h1), (w2, h2), padding = letterbox_geometry(width, height, res)
    resized = Image.fromarray(to_uint8(rgb)).resize((w1, h1), Image.Resampling.BICUBIC)
    tensor = torch.from_numpy(np.asarray(resized, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]
    if (w2, h2) != (w1, h1):
        tensor = F.interpolate(tensor, size=(h2, w2), mode="bilinear", align_corners=False, antialias=True)
    tensor = F.pad(tensor, padding, value=0.0)
    return tensor * 2.0 - 1.0, (width, height), (w2, h2), padding


# --- the model ----------------------------------------------------------------------------------
class DMCalib:
    """The DM-Calib calibration diffusion model (UNet + frozen SD 2.1 VAE + empty-prompt embedding).

    Build with `from_pretrained`, or directly from components (tests pass stand-ins): `unet` must be
    callable as unet(x8, t, encoder_hidden_states=..., return_dict=False)[0] with `.config.in_channels`
    == 8; `vae` an AutoencoderKL-like module; `prompt_embeds` [1, n, D].
    """

    def __init__(
        self,
        unet: Any,
        vae: Any,
        prompt_embeds: torch.Tensor,
        scheduler_config: dict[str, Any],
        *,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | str | None = None,
        processing_res: int = PROCESSING_RES,
        ranges: AngleRanges = DEFAULT_RANGES,
        max_batch: int | None = None,
    ) -> None:
        import torch

        from calib.sd_components import (
            CheckpointError,
            make_ddim_scheduler,
            torch_dtype,
        )

        if getattr(unet.config, "in_channels", None) != 8:
            raise CheckpointError(f"calibration UNet has in_channels={getattr(unet.config, 'in_channels', None)}, needs 8")
        self.device = torch.device(device)
        self.dtype = torch_dtype(dtype)
        self.unet = unet
        self.vae = vae
        self.prompt_embeds = prompt_embeds.to(self.device, self.dtype)
        cross = getattr(unet.config, "cross_attention_dim", None)
        if isinstance(cross, int) and cross != self.prompt_embeds.shape[-1]:
            raise CheckpointError(
                f"calibration UNet expects text features of size {cross}, the base's text encoder gives "
                f"{self.prompt_embeds.shape[-1]} (the base is not Stable Diffusion 2.1)"
            )
        self.scheduler_config = dict(scheduler_config)
        make_ddim_scheduler(self.scheduler_config)  # fails early on a broken config
        self.processing_res = int(processing_res)
        self.vae_scale_factor = 2 ** (len(vae.config.block_out_channels) - 1)
        if self.processing_res % self.vae_scale_factor:
            raise ValueError(f"processing_res {processing_res} is not a multiple of {self.vae_scale_factor}")
        self.latent_side = self.processing_res // self.vae_scale_factor
        self.ranges = ranges
        self.max_batch = max_batch

    # .. construction ..........................................................................
    @classmethod
    def from_pretrained(
        cls,
        root: str | Path | None = None,
        base: str | Path | None = None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | str | None = None,
        *,
        subfolders: Sequence[str] | None = None,
        attention_slicing: bool = False,
        vae_tiling: bool = False,
        processing_res: int = PROCESSING_RES,
        ranges: AngleRanges = DEFAULT_RANGES,
        max_batch: int | None = None,
    ) -> DMCalib:
        """Load from a local DM-Calib weights folder (`root`, or $DMCALIB_WEIGHTS; UNet in `calib/unet/`,
        `calib/` or `calib2/`, in_channels 8) and a local SD 2.1 base (`base`, or $DMCALIB_BASE).

        dtype: float32 (default), or float16 / bfloat16 (meant for CUDA). attention_slicing /
        vae_tiling trade speed for memory. max_batch: most UNet rows (image x member) per pass
        (None: the whole ensemble, and all images of a call, at once).
        """
        import torch

        from calib.sd_components import (
            CALIB_UNET_SUBFOLDERS,
            WEIGHTS_ENV,
            WEIGHTS_HINT,
            find_unet_dir,
            load_base,
            load_unet,
            prompt_embedding,
            resolve_root,
            torch_dtype,
        )

        dt = torch_dtype(dtype)
        if torch.device(device).type == "cpu" and dt == torch.float16:
            logger.warning("float16 on CPU is slow or unsupported; bfloat16 or float32 are the CPU choices")
        weights_root = resolve_root(root, WEIGHTS_ENV, WEIGHTS_HINT, "DM-Calib weights")
        unet_dir = find_unet_dir(weights_root, tuple(subfolders or CALIB_UNET_SUBFOLDERS), "calibration UNet")
        comps = load_base(base, device=device, dtype=dt)
        unet = load_unet(unet_dir, in_channels=8, out_channels=4, device=device, dtype=dt, what="calibration UNet")
        unet.requires_grad_(False)
        embeds = prompt_embedding(comps.tokenizer, comps.text_encoder, "")
        del comps.text_encoder  # only the empty-prompt embedding is needed (frees ~1.4 GB)
        if attention_slicing:
            unet.set_attention_slice("auto")
        if vae_tiling:
            comps.vae.enable_tiling()
        model = cls(unet, comps.vae, embeds, comps.scheduler_config, device=device, dtype=dt,
                    processing_res=processing_res, ranges=ranges, max_batch=max_batch)
        model.source = {"weights": str(unet_dir), "base": str(comps.paths.root)}
        logger.info("DM-Calib loaded: UNet %s, base %s, %s on %s", unet_dir, comps.paths.root, dt, device)
        return model

    # .. the three stages ........................................................................
    def encode_image(self, image: torch.Tensor) -> torch.Tensor:
        """[B, 3, R, R] in [-1, 1] -> image latents [B, 4, R/8, R/8] (encoder mean x 0.18215)."""
        import torch

        with torch.no_grad():
            dist = self.vae.encode(image.to(self.device, self.dtype)).latent_dist
            return dist.mode() * IMAGE_LATENT_SCALE

    def denoise(
        self,
        image_latents: torch.Tensor,
        noise: torch.Tensor,
        steps: int = 20,
        progress: bool = False,
    ) -> torch.Tensor:
        """DDIM (eta 0, v-prediction) from `noise` conditioned on `image_latents` (same shape
        [B, 4, r, r]); returns the final latents. Rows go through the UNet in chunks of `max_batch`."""
        import torch
        from tqdm import tqdm

        from calib.sd_components import make_ddim_scheduler

        if image_latents.shape != noise.shape:
            raise ValueError(f"image latents {tuple(image_latents.shape)} and noise {tuple(noise.shape)} differ in shape")
        scheduler = make_ddim_scheduler(self.scheduler_config)
        scheduler.set_timesteps(int(steps), device=self.device)
        rows = image_latents.shape[0]
        chunk = rows if not self.max_batch else max(1, int(self.max_batch))
        out = []
        for start in range(0, rows, chunk):
            cond = image_latents[start : start + chunk].to(self.device, self.dtype)
            # The scheduler works in float32 (as the latents); only the UNet runs in `dtype`.
            latents = noise[start : start + chunk].to(self.device, torch.float32) * scheduler.init_noise_sigma
            embeds = self.prompt_embeds.expand(cond.shape[0], -1, -1)
            bar = tqdm(scheduler.timesteps, desc="DM-Calib", leave=False, disable=not progress)
            with torch.no_grad():
                for t in bar:
                    x = torch.cat([scheduler.scale_model_input(latents, t).to(self.dtype), cond], dim=1)
                    v = self.unet(x, t, encoder_hidden_states=embeds, return_dict=False)[0].float()
                    latents = scheduler.step(v, t, latents, eta=0.0, return_dict=False)[0]
            out.append(latents)
        return torch.cat(out, dim=0)

    def decode_latents(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents [B, 4, r, r] -> 8-bit-quantised Camera Images [B, 3, R, R] float32 in [0, 1]."""
        import torch

        scale = float(getattr(self.vae.config, "scaling_factor", IMAGE_LATENT_SCALE))
        chunk = latents.shape[0] if not self.max_batch else max(1, int(self.max_batch))
        out = []
        with torch.no_grad():
            for start in range(0, latents.shape[0], chunk):
                part = latents[start : start + chunk].to(self.device, self.dtype) / scale
                img = self.vae.decode(part, return_dict=False)[0].float()
                img = (img / 2 + 0.5).clamp(0, 1)
                out.append((img * 255.0).round() / 255.0)
        return torch.cat(out, dim=0).cpu()

    # .. the public call ........................................................................
    def initial_noise(self, seed: int, ensemble: int) -> torch.Tensor:
        """Seeded N(0, 1) noise [ensemble, 4, r, r] (float32, CPU generator)."""
        import torch

        generator = torch.Generator("cpu").manual_seed(int(seed))
        return torch.randn((ensemble, 4, self.latent_side, self.latent_side), generator=generator, dtype=torch.float32)

    def calibrate(
        self,
        image: Any,
        steps: int = 20,
        ensemble: int = 3,
        seed: int = 666,
        latents: Any = None,
        *,
        progress: bool = False,
    ) -> DMCalibResult | list[DMCalibResult]:
        """Calibrate one image (path, LoadedImage or H x W x 3 array) -> DMCalibResult, or a list of
        images -> list of results (processed together: all members of all images in one UNet batch,
        unless `max_batch` limits it; every image gets the same seeded noise, as the reference).

        latents: [ensemble, 4, R/8, R/8] initial noise replacing the seeded one (for a list: one
        such tensor per image, or [n_images · ensemble, 4, R/8, R/8]).

        The intrinsics are at the original image size in the OpenCV convention; the reference's
        -0.5 px principal-point bias is NOT reproduced (pass the result through
        `Intrinsics(fx, fy, cx - 0.5, cy - 0.5, ...)` to imitate it). Gray / RGBA / 16-bit inputs are
        converted to 8-bit RGB first (the reference feeds them to the VAE unconverted).
        Raises ValueError when a Camera Image cannot be fitted (e.g. fully saturated).
        """
        import torch

        single = not isinstance(image, (list, tuple))
        images = [image] if single else list(image)
        if not images:
            return []
        if ensemble < 1 or steps < 1:
            raise ValueError(f"steps and ensemble must be >= 1, got steps={steps}, ensemble={ensemble}")
        shape = (ensemble, 4, self.latent_side, self.latent_side)
        noise = self._noise_for(len(images), latents, seed, ensemble, single)
        prepped = [preprocess(im, self.processing_res) for im in images]
        batch = torch.cat([p[0] for p in prepped], dim=0)
        cond = self.encode_image(batch).repeat_interleave(ensemble, dim=0)
        final = self.denoise(cond, noise, steps=steps, progress=progress)
        maps = self.decode_latents(final).numpy().reshape(len(images), ensemble, 3, self.processing_res, self.processing_res)
        results = [self._fit(maps[i], *prepped[i][1:]) for i in range(len(images))]
        logger.debug("DM-Calib: %d image(s), latents %s", len(images), shape)
        return results[0] if single else results

    def _noise_for(self, n_images: int, latents: Any, seed: int, ensemble: int, single: bool) -> torch.Tensor:
        import torch

        shape = (ensemble, 4, self.latent_side, self.latent_side)
        if latents is None:
            return torch.cat([self.initial_noise(seed, ensemble) for _ in range(n_images)], dim=0)
        if isinstance(latents, (list, tuple)):
            parts = [torch.as_tensor(x, dtype=torch.float32) for x in latents]
        else:
            t = torch.as_tensor(latents, dtype=torch.float32)
            parts = list(t.reshape(n_images, *shape)) if t.numel() == n_images * math.prod(shape) else [t]
        if len(parts) != n_images or any(tuple(p.shape) != shape for p in parts):
            raise ValueError(
                f"latents must be {n_images} tensor(s) of shape {list(shape)}, got {[list(p.shape) for p in parts]}"
            )
        return torch.cat(parts, dim=0)

    def _fit(self, members: np.ndarray, original: tuple[int, int], processing: tuple[int, int], padding: tuple[int, int, int, int]) -> DMCalibResult:
        """members: (E, 3, R, R) quantised maps in [0, 1] -> the result (K at the original size)."""
        width, height = original
        mean_map = members.mean(axis=0).astype(np.float32)

        def fit(map_chw: np.ndarray) -> tuple[Intrinsics, FitReport]:
            signed = from_unit(np.ascontiguousarray(map_chw.transpose(1, 2, 0)))
            k, report = decode(signed, padding=padding, ranges=self.ranges)
            if (k.width, k.height) != processing:
                raise RuntimeError(f"decoded frame {k.width}x{k.height} != processing size {processing}")
            return k.resized_to(width, height), report

        intrinsics, report = fit(mean_map)
        per_member = [fit(m)[0] for m in members] if len(members) > 1 else [intrinsics]
        spread = {
            name: float(np.std([getattr(m, name) for m in per_member])) for name in ("fx", "fy", "cx", "cy")
        }
        return DMCalibResult(intrinsics, mean_map, tuple(int(p) for p in padding), tuple(processing), per_member, spread, report)


# --- registry estimator ---------------------------------------------------------------------------
_MODEL_CACHE: dict[tuple, DMCalib] = {}


def _cached_model(weights: Any, base: Any, device: str, dtype: str | None, **kwargs: Any) -> DMCalib:
    key = (str(weights), str(base), str(device), str(dtype), tuple(sorted(kwargs.items())))
    if key not in _MODEL_CACHE:
        _MODEL_CACHE.clear()  # one model at a time: several GB each
        _MODEL_CACHE[key] = DMCalib.from_pretrained(weights, base=base, device=device, dtype=dtype, **kwargs)
    return _MODEL_CACHE[key]


def estimate_dmcalib(request: Any) -> list[Any]:
    """Registry entry (`calib.registry`): DM-Calib intrinsics for every image of the request.

    request.options: dmcalib_weights (else $DMCALIB_WEIGHTS), dmcalib_base (else $DMCALIB_BASE),
    device ("cpu"), dtype / dmcalib_dtype, steps (20), ensemble (3), seed (666), batch_size (images per
    call, 4), attention_slicing, vae_tiling. Confidence: `confidence_from_spread`. Raises
    CalibrationError (CheckpointError) when the weights or base are missing; an image whose Camera
    Image cannot be fitted gets an Estimate with intrinsics None and the reason.
    """
    from calib.sd_components import BASE_ENV, WEIGHTS_ENV

    Estimate = _estimate_class()
    opts = dict(getattr(request, "options", {}) or {})
    weights = opts.get("dmcalib_weights") or os.environ.get(WEIGHTS_ENV)
    base = opts.get("dmcalib_base") or os.environ.get(BASE_ENV)
    device = str(opts.get("device") or "cpu")
    dtype = opts.get("dmcalib_dtype") or opts.get("dtype")
    model = _cached_model(weights, base, device, dtype,
                          attention_slicing=bool(opts.get("attention_slicing", False)),
                          vae_tiling=bool(opts.get("vae_tiling", False)))
    steps = int(opts.get("steps") or 20)
    ensemble = int(opts.get("ensemble") or 3)
    seed = int(opts.get("seed", 666))
    batch_size = max(1, int(opts.get("batch_size") or 4))
    inputs = list(request.inputs)
    out: list[Any] = []
    for start in range(0, len(inputs), batch_size):
        chunk = inputs[start : start + batch_size]
        try:
            results = model.calibrate(chunk, steps=steps, ensemble=ensemble, seed=seed)
        except ValueError as exc:  # a map that cannot be fitted: retry one by one to isolate it
            results = []
            for item in chunk:
                try:
                    results.append(model.calibrate(item, steps=steps, ensemble=ensemble, seed=seed))
                except ValueError as inner:
                    results.append(inner)
            logger.debug("DM-Calib batch failed (%s); images calibrated one by one", exc)
        for res in results:
            if isinstance(res, Exception):
                out.append(Estimate(None, 0.0, note=f"DM-Calib Camera Image could not be fitted: {res}"))
                continue
            note = (f"DM-Calib, {ensemble} member(s), {steps} steps; spread fx {res.spread['fx']:.1f} px, "
                    f"cx {res.spread['cx']:.1f} px")
            out.append(Estimate(res.intrinsics, res.confidence, note=note,
                                extra={"spread": res.spread, "members": [m.to_dict() for m in res.members]}))
    return out


def _estimate_class() -> Any:
    try:
        from calib.registry import Estimate
    except ImportError:  # the registry lands with the architecture issue; same fields
        @dataclass
        class Estimate:  # type: ignore[no-redef]
            intrinsics: Intrinsics | None
            confidence: float
            note: str = ""
            extra: dict[str, Any] = field(default_factory=dict)

    return Estimate
