"""DM-Calib one-step metric depth: `DMDepth.from_pretrained(root, base=...)` and `.estimate(image, K)`.

The model (as the reference `DepthEstimationPipeline` runs it):
1. The image is resized so that its long side is 768 px (factor f = min(768/W, 768/H), size
   (int(W·f), int(H·f)), bicubic, on 8-bit RGB; no padding) and mapped to [-1, 1].
2. The Camera Image of the GIVEN intrinsics in that resized frame: K is converted exactly
   (`Intrinsics.resized_to`, pixel centres kept consistent), its rays go through the pixel
   centres, channels [θ_n, φ_n, gray] (see `calib.camera_image`; gray from the [-1, 1] RGB).
3. Both are encoded by the SD 2.1 VAE encoder (+ quant_conv), mean × 0.18215; the UNet gets
   [RGB latent, Camera-Image latent] (8 channels), t = num_train_timesteps (1000) and the domain
   prompt ("indoor geometry", ...) embedding; ONE deterministic pass, no noise, no scheduler step.
4. The 4-channel output / 0.18215 goes through post_quant_conv and the fine-tuned decoder; the
   mean over its 3 output channels is x. Range mapping: x ← clip(x, -10, 10)/10 with scale_10,
   else clip(x, -1, 1); d01 = (x + 1)/2.
5. d01 (at the decoder's output size) is resized back to the original W x H (bicubic, float),
   clipped to [0, 1] and multiplied by the domain's maximum depth (50 m indoor, 150 m outdoor,
   10 m object with domain_specify; 150 m without).
Depth is z-depth in metres along the optical axis (OpenCV camera axes) at the original size.

Weights: `root/depth/` or `root/depth_safe/` (config.json + diffusion_pytorch_model.safetensors,
in_channels 8) and the fine-tuned decoder `vae_decoder.safetensors` beside it (a state dict of
`AutoencoderKL.decoder`, keys with or without a `decoder.` prefix). The legacy `vae_decoder.pth`
is a pickled module; it is refused unless `allow_pickled_decoder=True`, and even then it is read
with `torch.load(weights_only=True)` allowing only the module classes of a diffusers Decoder.
"""

from __future__ import annotations

import logging
import pickle
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calib.camera import Intrinsics
from calib.camera_image import DEFAULT_RANGES, AngleRanges, encode
from calib.sd_components import (
    DEPTH_UNET_SUBFOLDERS,
    WEIGHTS_ENV,
    WEIGHTS_HINT,
    CheckpointError,
    find_unet_dir,
    load_base,
    load_state_dict_file,
    load_unet,
    prompt_embedding,
    resolve_root,
    torch_dtype,
)
from depth.result import DepthResult

if TYPE_CHECKING:
    import torch

logger = logging.getLogger(__name__)

__all__ = [
    "DECODER_NAMES",
    "DOMAIN_MAX_DEPTH_M",
    "DOMAIN_PROMPTS",
    "LATENT_SCALE",
    "PROCESSING_RES",
    "UNSPECIFIED_MAX_DEPTH_M",
    "DMDepth",
    "depth_camera_image",
    "domain_scale",
    "load_depth_decoder",
    "processing_size",
    "range_map",
    "resize_back",
    "resize_rgb",
]

#: Domain -> text prompt of the depth UNet ("none": the empty prompt).
DOMAIN_PROMPTS = {"indoor": "indoor geometry", "outdoor": "outdoor geometry", "object": "object geometry", "none": ""}
#: Domain -> metric depth of d01 = 1 (the reference's `domain_dist`), metres.
DOMAIN_MAX_DEPTH_M = {"indoor": 50.0, "outdoor": 150.0, "object": 10.0}
#: Metric depth of d01 = 1 without domain_specify, metres.
UNSPECIFIED_MAX_DEPTH_M = 150.0
#: Latent scale hard-coded by the reference (SD 2.1's VAE scaling factor).
LATENT_SCALE = 0.18215
#: Long side of the processing resolution.
PROCESSING_RES = 768
#: Decoder file names in the order tried.
DECODER_NAMES = ("vae_decoder.safetensors", "vae_decoder.pth")

CONVERT_HINT = (
    "convert it once on a trusted machine: python -c \"import torch, safetensors.torch as st; "
    "m = torch.load('vae_decoder.pth', weights_only=False); st.save_file(m.state_dict(), 'vae_decoder.safetensors')\" "
    "(or pass allow_pickled_decoder=True / --allow-pickled-decoder to read it with a class allow-list)"
)


# --- pure steps (no torch) --------------------------------------------------------------------
def processing_size(width: int, height: int, max_side: int = PROCESSING_RES) -> tuple[int, int]:
    """(w, h) of the resized image: f = min(max_side/W, max_side/H), (int(W·f), int(H·f)) (truncation,
    as the reference; small images are upscaled)."""
    f = min(max_side / width, max_side / height)
    return max(1, int(width * f)), max(1, int(height * f))


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) RGB (float in [0, 1] or uint8) -> (h, w, 3) uint8 resized to size = (w, h) with PIL
    bicubic (PIL's default filter, as the reference), on 8-bit values."""
    from PIL import Image

    from calib.image_io import to_uint8

    arr = np.asarray(rgb)
    u8 = arr if arr.dtype == np.uint8 else to_uint8(np.clip(arr, 0.0, 1.0))
    if (u8.shape[1], u8.shape[0]) == tuple(size):
        return np.ascontiguousarray(u8)
    return np.asarray(Image.fromarray(u8, "RGB").resize(tuple(size), Image.Resampling.BICUBIC))


def depth_camera_image(
    intrinsics: Intrinsics, rgb_uint8: np.ndarray, ranges: AngleRanges = DEFAULT_RANGES
) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
    """Inputs of the depth UNet for an image already resized to the processing size.

    intrinsics: the camera of the ORIGINAL image (OpenCV pixels); it is converted exactly to the
    resized frame (`resized_to(w, h)`). Returns (rgb (3, h, w) float32 in [-1, 1] = u8/255·2 − 1,
    camera image (3, h, w) float32 = [θ_n, φ_n, gray] with gray = (0.299 R + 0.587 G + 0.114 B)/1
    of the [-1, 1] RGB, the resized intrinsics).
    """
    h, w = rgb_uint8.shape[:2]
    cam = intrinsics.resized_to(w, h)
    rgb = (rgb_uint8.astype(np.float64) / 255.0 * 2.0 - 1.0).astype(np.float32).transpose(2, 0, 1)
    angles = encode(cam, None, ranges)  # (h, w, 3), channel 2 = 0
    gray = (0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]) / (0.299 + 0.587 + 0.114)
    camera = np.stack([angles[..., 0], angles[..., 1], gray]).astype(np.float32)
    return rgb, camera, cam


def range_map(x: np.ndarray, scale_10: bool = True) -> np.ndarray:
    """Decoder output x -> d01 ∈ [0, 1]: (clip(x, -10, 10)/10 + 1)/2 with scale_10, else (clip(x, -1, 1) + 1)/2."""
    x = np.asarray(x, dtype=np.float32)
    x = np.clip(x, -10.0, 10.0) / 10.0 if scale_10 else np.clip(x, -1.0, 1.0)
    return ((x + 1.0) / 2.0).astype(np.float32)


def domain_scale(domain: str, domain_specify: bool = True) -> float:
    """Metres of d01 = 1: the domain's maximum (50 indoor, 150 outdoor, 10 object) with
    domain_specify, else 150 (for every domain)."""
    if domain not in DOMAIN_PROMPTS:
        raise ValueError(f"unknown depth domain {domain!r}; use one of {', '.join(DOMAIN_PROMPTS)}")
    if not domain_specify:
        return UNSPECIFIED_MAX_DEPTH_M
    if domain not in DOMAIN_MAX_DEPTH_M:
        raise ValueError(f"domain {domain!r} has no metric scale; use domain_specify=False (150 m) with it")
    return DOMAIN_MAX_DEPTH_M[domain]


def resize_back(d01: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(h', w') float depth in [0, 1] -> (H, W) at size = (W, H): PIL bicubic on the float image
    (the reference's default filter), then clipped to [0, 1]."""
    from PIL import Image

    d = np.asarray(d01, dtype=np.float32)
    if (d.shape[1], d.shape[0]) != tuple(size):
        d = np.asarray(Image.fromarray(d, "F").resize(tuple(size), Image.Resampling.BICUBIC))
    return np.clip(d, 0.0, 1.0).astype(np.float32)


# --- decoder loading --------------------------------------------------------------------------
def _find_decoder(unet_dir: Path, root: Path) -> Path:
    for folder in dict.fromkeys((unet_dir, root)):
        for name in DECODER_NAMES:
            if (folder / name).is_file():
                return folder / name
    raise CheckpointError(
        f"{unet_dir}: no fine-tuned depth VAE decoder (vae_decoder.safetensors) beside the depth UNet; {WEIGHTS_HINT}"
    )


def _decoder_allow_list(decoder: Any) -> list[type]:
    """The classes a pickled diffusers Decoder of this structure consists of (modules, attention processors)."""
    classes: set[type] = set()
    for module in decoder.modules():
        classes.add(type(module))
        processor = getattr(module, "processor", None)
        if processor is not None:
            classes.add(type(processor))
    return sorted(classes, key=lambda c: f"{c.__module__}.{c.__qualname__}")


def _read_pickled_decoder(path: Path, decoder: Any) -> dict[str, torch.Tensor]:
    """State dict of a legacy pickled decoder module, unpickled with weights_only=True and only the
    classes of a diffusers Decoder allowed (plain state dicts load without any allowed class)."""
    import torch

    try:
        return load_state_dict_file(path)
    except CheckpointError:
        pass  # not a plain state dict: try the whole-module pickle with the allow-list
    try:
        with torch.serialization.safe_globals(_decoder_allow_list(decoder)):
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, AttributeError, EOFError, ValueError, TypeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:300]
        raise CheckpointError(
            f"{path}: refused: the pickle needs objects outside the Decoder allow-list ({first}); {CONVERT_HINT}"
        ) from None
    if not isinstance(obj, torch.nn.Module):
        raise CheckpointError(f"{path}: holds a {type(obj).__name__}, not a decoder module or state dict")
    return obj.state_dict()


def load_depth_decoder(path: str | Path, vae: Any, allow_pickled_decoder: bool = False) -> None:
    """Replace `vae.decoder`'s weights by the fine-tuned depth decoder at `path` (strict match).

    `.safetensors`: a decoder state dict, keys with or without the `decoder.` prefix (a full VAE
    state dict is accepted too: only its `decoder.*` entries are taken). `.pth`: refused unless
    allow_pickled_decoder (then read as `_read_pickled_decoder` does, with a warning).
    """
    path = Path(path)
    if path.suffix == ".safetensors":
        state = load_state_dict_file(path)
    else:
        if not allow_pickled_decoder:
            raise CheckpointError(f"{path}: a pickled decoder is refused (pickles can run code); {CONVERT_HINT}")
        logger.warning("%s: reading a pickled decoder (opt-in; weights_only=True with a class allow-list)", path)
        state = _read_pickled_decoder(path, vae.decoder)
    if any(k.startswith("decoder.") for k in state):
        state = {k[len("decoder."):]: v for k, v in state.items() if k.startswith("decoder.")}
    try:
        vae.decoder.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = (str(exc).strip().splitlines() or ["mismatch"])
        raise CheckpointError(
            f"{path}: does not match the base VAE's decoder ({' '.join(s.strip() for s in first[:2])[:300]})"
        ) from None


# --- the model --------------------------------------------------------------------------------
@dataclass
class _Prepared:
    size: tuple[int, int]  # original (W, H)
    rgb: np.ndarray  # (3, h, w) [-1, 1]
    camera: np.ndarray  # (3, h, w) [-1, 1]
    intrinsics: Intrinsics  # original frame


@dataclass
class DMDepth:
    """The DM-Calib metric-depth model (depth UNet + fine-tuned VAE decoder + SD 2.1 parts)."""

    unet: Any
    vae: Any
    tokenizer: Any
    text_encoder: Any
    num_train_timesteps: int = 1000
    device: Any = "cpu"
    dtype: Any = None
    source: str = "dmcalib"
    ranges: AngleRanges = DEFAULT_RANGES
    max_side: int = PROCESSING_RES
    _prompts: dict = field(default_factory=dict, repr=False)

    @classmethod
    def from_pretrained(
        cls,
        root: str | Path | None,
        base: str | Path | None = None,
        device: str | torch.device = "cpu",
        dtype: str | torch.dtype | None = None,
        allow_pickled_decoder: bool = False,
        ranges: AngleRanges = DEFAULT_RANGES,
        attention_slicing: bool = False,
        vae_tiling: bool = False,
        max_side: int = PROCESSING_RES,
    ) -> DMDepth:
        """Load from a local DM-Calib folder (`root`, or $DMCALIB_WEIGHTS) and a local SD 2.1 base
        (`base`, or $DMCALIB_BASE). max_side: long side of the processing resolution (768, the
        reference's --processing_res; the released model is trained at 768). Raises CheckpointError
        with a one-line reason and what to get."""
        root_dir = resolve_root(root, WEIGHTS_ENV, WEIGHTS_HINT, "DM-Calib weights")
        unet_dir = find_unet_dir(root_dir, DEPTH_UNET_SUBFOLDERS, what="depth UNet")
        decoder_file = _find_decoder(unet_dir, root_dir)
        if decoder_file.suffix != ".safetensors" and not allow_pickled_decoder:
            raise CheckpointError(f"{decoder_file}: a pickled decoder is refused (pickles can run code); {CONVERT_HINT}")
        dt = torch_dtype(dtype)
        unet = load_unet(unet_dir, 8, 4, device, dt, what="depth UNet")
        parts = load_base(base, device, dt)
        vae = parts.vae
        load_depth_decoder(decoder_file, vae, allow_pickled_decoder)  # copies into vae's device / dtype
        if attention_slicing:
            unet.set_attention_slice("auto")
        if vae_tiling:
            vae.enable_tiling()
        timesteps = int(parts.scheduler_config.get("num_train_timesteps", 1000))
        logger.info("DM-Calib depth: UNet %s, decoder %s, base %s", unet_dir, decoder_file, parts.paths.root)
        return cls(unet, vae, parts.tokenizer, parts.text_encoder, timesteps, device, dt,
                   f"dmcalib:{unet_dir}", ranges, int(max_side))

    # --- steps ------------------------------------------------------------------------------
    def prepare(self, image: Any, intrinsics: Intrinsics) -> _Prepared:
        """Resize the image to the processing size and build its Camera Image from `intrinsics`."""
        from calib.image_io import as_rgb_float

        rgb = np.asarray(image) if isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 \
            and image.shape[2] == 3 else as_rgb_float(image)
        H, W = rgb.shape[:2]
        if (intrinsics.width, intrinsics.height) != (W, H):
            raise ValueError(f"intrinsics are for {intrinsics.width}x{intrinsics.height} but the image is {W}x{H}")
        small = resize_rgb(rgb, processing_size(W, H, self.max_side))
        rgb_n, camera, _ = depth_camera_image(intrinsics, small, self.ranges)
        return _Prepared((W, H), rgb_n, camera, intrinsics)

    def text_embedding(self, domain: str) -> torch.Tensor:
        """[1, n, D] embedding of the domain prompt (cached)."""
        if domain not in DOMAIN_PROMPTS:
            raise ValueError(f"unknown depth domain {domain!r}; use one of {', '.join(DOMAIN_PROMPTS)}")
        if domain not in self._prompts:
            emb = prompt_embedding(self.tokenizer, self.text_encoder, DOMAIN_PROMPTS[domain])
            self._prompts[domain] = emb.to(device=self.device, dtype=self._dtype())
        return self._prompts[domain]

    def _dtype(self) -> torch.dtype:
        return torch_dtype(self.dtype)

    def encode_latent(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, h, w) in [-1, 1] -> VAE encoder + quant_conv mean × 0.18215."""
        return self.vae.encode(images).latent_dist.mean * LATENT_SCALE

    def decode_raw(self, latent: torch.Tensor) -> torch.Tensor:
        """UNet output latent -> x: post_quant_conv + decoder, mean over the output channels, (B, h', w')."""
        return self.vae.decode(latent / LATENT_SCALE).sample.mean(dim=1)

    def predict_raw(self, rgb: np.ndarray, camera: np.ndarray, domain: str) -> np.ndarray:
        """(B, 3, h, w) RGB and Camera Image in [-1, 1] -> decoder output x (B, h', w') float32:
        one UNet pass at t = num_train_timesteps on [RGB latent, Camera latent]."""
        import torch

        dt = self._dtype()
        with torch.no_grad():
            rgb_t = torch.from_numpy(np.ascontiguousarray(rgb)).to(self.device, dt)
            cam_t = torch.from_numpy(np.ascontiguousarray(camera)).to(self.device, dt)
            x8 = torch.cat([self.encode_latent(rgb_t), self.encode_latent(cam_t)], dim=1)
            emb = self.text_embedding(domain).repeat(x8.shape[0], 1, 1)
            t = torch.full((x8.shape[0],), float(self.num_train_timesteps), device=self.device)
            out = self.unet(x8, t, encoder_hidden_states=emb).sample
            return self.decode_raw(out).float().cpu().numpy()

    # --- public -----------------------------------------------------------------------------
    def estimate(
        self,
        image: Any,
        intrinsics: Intrinsics,
        domain: str = "outdoor",
        scale_10: bool = True,
        domain_specify: bool = True,
    ) -> DepthResult:
        """Metric depth of `image` (path, LoadedImage or (H, W, 3) array) taken with `intrinsics`
        (OpenCV pixels, of that image). Returns DepthResult (.depth float32 metres at the original size,
        0 where d01 = 0)."""
        return self.estimate_batch([image], [intrinsics], domain, scale_10, domain_specify)[0]

    def estimate_batch(
        self,
        images: Sequence[Any],
        intrinsics: Sequence[Intrinsics],
        domain: str = "outdoor",
        scale_10: bool = True,
        domain_specify: bool = True,
        batch_size: int = 4,
    ) -> list[DepthResult]:
        """`estimate` for several images; images with the same processing size share UNet batches of
        up to `batch_size` (results equal the one-at-a-time ones up to float rounding)."""
        if len(images) != len(intrinsics):
            raise ValueError(f"{len(images)} images but {len(intrinsics)} intrinsics")
        scale = domain_scale(domain, domain_specify)
        prepared = [self.prepare(im, K) for im, K in zip(images, intrinsics)]
        groups: dict[tuple[int, ...], list[int]] = {}
        for k, p in enumerate(prepared):
            groups.setdefault(p.rgb.shape, []).append(k)
        results: list[DepthResult | None] = [None] * len(prepared)
        for members in groups.values():
            for start in range(0, len(members), max(1, batch_size)):
                chunk = members[start:start + max(1, batch_size)]
                raw = self.predict_raw(np.stack([prepared[k].rgb for k in chunk]),
                                       np.stack([prepared[k].camera for k in chunk]), domain)
                for k, x in zip(chunk, raw):
                    results[k] = self._result(prepared[k], x, scale, domain, scale_10, domain_specify)
        return [r for r in results if r is not None]

    def _result(self, prep: _Prepared, raw: np.ndarray, scale: float, domain: str, scale_10: bool,
                domain_specify: bool) -> DepthResult:
        depth = (resize_back(range_map(raw, scale_10), prep.size) * np.float32(scale)).astype(np.float32)
        valid = np.isfinite(depth) & (depth > 0)
        depth = np.where(valid, depth, 0.0).astype(np.float32)
        info = {"domain": domain, "scale_10": scale_10, "domain_specify": domain_specify, "max_depth_m": scale,
                "processing_size": [int(prep.rgb.shape[2]), int(prep.rgb.shape[1])]}
        return DepthResult(depth, valid, self.source, prep.intrinsics, info)

