"""Fine-tuning of the DM-Calib calibration UNet (the reference releases no training code).

Model: the SD 2.1 UNet with conv_in widened from 4 to 8 input channels (the new weights: the
original kernel duplicated over both halves and halved, so that at initialisation an image latent
equal to the noisy latent gives the stock UNet's output, as Marigold / DiffCalib initialise
theirs), or an existing DM-Calib UNet to continue from. VAE and text encoder stay frozen; the
conditioning is the empty prompt. Loss: MSE between the UNet's output for
[noisy Camera-Image latent, image latent x 0.18215] and the v-target of the base's DDPM schedule,
with multi-resolution (pyramid) noise. Optimiser AdamW.

Samples are (image, intrinsics) pairs, augmented with exact intrinsics:
- random scale r_x, r_y ~ U(1, max_scale) and a random crop back to the original size
  (K' = crop(scale(K)), OpenCV pixel centres), with probability `scale_prob`;
- the inference preprocessing (long side -> R, letterbox to R x R);
- letterbox augmentation: with probability `letterbox_prob` a band of 1..30 px (at R = 768) on
  top + bottom or left + right of the real image is zeroed, the Camera Image there set to -1.
Every step draws one dataset with equal probability and a batch from it.
Checkpoints are written in the released layout (`OUT/calib/unet/` config.json +
diffusion_pytorch_model.safetensors) and read back by `calib.dmcalib.DMCalib.from_pretrained`;
`OUT/train_state.pt` (tensors / numbers only, loaded with weights_only=True) makes runs resumable.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from calib.camera import Intrinsics
from calib.camera_image import DEFAULT_RANGES, AngleRanges, encode

if TYPE_CHECKING:
    import torch

logger = logging.getLogger(__name__)

__all__ = [
    "TrainConfig",
    "TrainDataset",
    "TrainSample",
    "TrainSummary",
    "augment_scale_crop",
    "dataset_from_colmap",
    "dataset_from_folder",
    "encode_pair",
    "letterbox_sample",
    "make_noise_scheduler",
    "multires_noise",
    "train",
    "v_prediction_loss",
    "widen_conv_in",
]

UNET_SUBFOLDER = "calib/unet"
STATE_FILE = "train_state.pt"


# --- data -------------------------------------------------------------------------------------------
@dataclass
class TrainSample:
    """One training pair: an image (path or (H, W, 3) array) and its intrinsics at the image's size."""

    image: Any
    intrinsics: Intrinsics


@dataclass
class TrainDataset:
    name: str
    samples: list[TrainSample]

    def __len__(self) -> int:
        return len(self.samples)


def dataset_from_folder(folder: str | Path) -> TrainDataset:
    """Images of `folder` (or `folder/images/`) with `folder/intrinsics.json` ({file name: {fx, fy, cx,
    cy, width, height}}, the format `calibrate -o` writes); intrinsics rescaled to each image's size."""
    from calib.auto import read_intrinsics_file
    from calib.image_io import list_images, read_image

    folder = Path(folder)
    table = read_intrinsics_file(folder / "intrinsics.json")
    samples = []
    for path in list_images(folder):
        k = table.get(path.name)
        if k is None:
            logger.warning("%s: not in %s, skipped", path, folder / "intrinsics.json")
            continue
        img = read_image(path)
        if (img.width, img.height) != (k.width, k.height):
            k = k.resized_to(img.width, img.height)
        samples.append(TrainSample(img.rgb, k))
    if not samples:
        raise ValueError(f"{folder}: no image of the folder is listed in intrinsics.json")
    return TrainDataset(folder.name, samples)


def dataset_from_colmap(model_dir: str | Path, images_dir: str | Path | None = None) -> TrainDataset:
    """Registered images of a COLMAP model (cameras/images .bin or .txt, read by pycolmap) with their
    pinhole intrinsics (OpenCV convention); images from `images_dir`, else `images/` beside or above
    the model. Cameras with distortion are skipped (the Camera Image models a pinhole)."""
    import pycolmap

    model_dir = Path(model_dir)
    for sub in ("", "sparse/0", "sparse"):
        if (model_dir / sub / "cameras.bin").exists() or (model_dir / sub / "cameras.txt").exists():
            model_dir = model_dir / sub
            break
    else:
        raise ValueError(f"{model_dir}: no COLMAP model (cameras.bin / cameras.txt) found")
    if images_dir is None:
        for cand in (model_dir / "images", model_dir.parent / "images", model_dir.parent.parent / "images"):
            if cand.is_dir():
                images_dir = cand
                break
        else:
            raise ValueError(f"{model_dir}: no images/ folder next to the COLMAP model")
    rec = pycolmap.Reconstruction(str(model_dir))
    samples = []
    for image in rec.images.values():
        camera = rec.cameras[image.camera_id]
        try:
            k = Intrinsics.from_pycolmap(camera)
        except ValueError as exc:
            logger.warning("%s: camera %d skipped (%s)", model_dir, image.camera_id, exc)
            continue
        path = Path(images_dir) / image.name
        if path.exists():
            samples.append(TrainSample(path, k))
    if not samples:
        raise ValueError(f"{model_dir}: no usable pinhole image found")
    return TrainDataset(model_dir.parent.name if model_dir.name in ("0", "sparse") else model_dir.name, samples)


# --- augmentation -----------------------------------------------------------------------------------
def augment_scale_crop(rgb: np.ndarray, k: Intrinsics, rng: np.random.Generator, max_scale: float = 2.0) -> tuple[np.ndarray, Intrinsics]:
    """Enlarge by r_x, r_y ~ U(1, max_scale) (independent) and crop a random window of the original
    size; returns the image and its exact intrinsics (OpenCV pixel centres)."""
    import cv2

    height, width = rgb.shape[:2]
    rx, ry = rng.uniform(1.0, max_scale, size=2)
    ox = int(rng.integers(0, max(1, math.floor(width * rx - width) + 1)))
    oy = int(rng.integers(0, max(1, math.floor(height * ry - height) + 1)))
    # destination pixel (u, v) <- enlarged (u + ox, v + oy) <- source ((u + ox + 0.5) / rx - 0.5, ...)
    M = np.array([[1.0 / rx, 0.0, (ox + 0.5) / rx - 0.5], [0.0, 1.0 / ry, (oy + 0.5) / ry - 0.5]])
    out = cv2.warpAffine(rgb, M, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
    scaled = k.scaled(rx, ry)
    return out, Intrinsics(scaled.fx, scaled.fy, scaled.cx - ox, scaled.cy - oy, width, height)


def letterbox_sample(
    rgb: np.ndarray,
    k: Intrinsics,
    res: int,
    rng: np.random.Generator | None = None,
    letterbox_prob: float = 0.0,
    max_band: int = 30,
    ranges: AngleRanges = DEFAULT_RANGES,
) -> tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]:
    """The inference preprocessing applied to a training pair.

    Returns (image (3, res, res) float32 in [-1, 1], Camera Image (3, res, res) in [-1, 1] of the
    resized camera (angle channels + grayscale; -1 in the letterbox), padding (l, r, t, b)).
    With probability `letterbox_prob` an extra band of 1..max_band·res/768 px is blanked on two
    opposite sides of the real image (image 0 -> -1, Camera Image -1), K unchanged.
    """
    import cv2

    from calib.dmcalib import letterbox_geometry

    height, width = rgb.shape[:2]
    _, (w2, h2), padding = letterbox_geometry(width, height, res)
    left, _right, top, _bottom = padding
    interp = cv2.INTER_AREA if w2 < width else cv2.INTER_CUBIC
    small = np.clip(cv2.resize(np.asarray(rgb, np.float32), (w2, h2), interpolation=interp), 0.0, 1.0)
    k_small = k.resized_to(w2, h2)
    cam = encode(k_small, small, ranges)  # (h2, w2, 3) in [-1, 1]
    img = small * 2.0 - 1.0
    if rng is not None and letterbox_prob > 0 and rng.random() < letterbox_prob:
        band = int(rng.integers(1, max(2, round(max_band * res / 768) + 1)))
        if rng.random() < 0.5 and h2 > 2 * band + 2:
            img[:band], img[h2 - band :], cam[:band], cam[h2 - band :] = -1, -1, -1, -1
        elif w2 > 2 * band + 2:
            img[:, :band], img[:, w2 - band :], cam[:, :band], cam[:, w2 - band :] = -1, -1, -1, -1
    out_img = -np.ones((3, res, res), np.float32)
    out_cam = -np.ones((3, res, res), np.float32)
    out_img[:, top : top + h2, left : left + w2] = img.transpose(2, 0, 1)
    out_cam[:, top : top + h2, left : left + w2] = cam.transpose(2, 0, 1)
    return out_img, out_cam, padding


def multires_noise(shape: Sequence[int], generator: torch.Generator, iterations: int = 6, discount: float = 0.3) -> torch.Tensor:
    """Pyramid ("multi-resolution") noise: N(0, 1) plus bilinearly upsampled coarser N(0, 1) layers
    with weights discount^i at scales 1/2^i, renormalised to unit std per sample (CPU, float32)."""
    import torch
    import torch.nn.functional as F

    b, c, h, w = shape
    noise = torch.randn((b, c, h, w), generator=generator)
    for i in range(1, iterations + 1):
        hh, ww = max(1, h >> i), max(1, w >> i)
        layer = torch.randn((b, c, hh, ww), generator=generator)
        noise = noise + F.interpolate(layer, size=(h, w), mode="bilinear", align_corners=False) * discount**i
        if hh == 1 or ww == 1:
            break
    return noise / noise.flatten(1).std(dim=1).view(b, 1, 1, 1)


# --- model ------------------------------------------------------------------------------------------
def widen_conv_in(unet: Any, in_channels: int = 8) -> Any:
    """Widen a 4-channel UNet's conv_in to `in_channels`: kernel repeated over the new inputs and
    divided by the repeat factor (bias unchanged); config.in_channels updated. In place; returns it."""
    import torch

    old = unet.conv_in
    if old.in_channels == in_channels:
        return unet
    if in_channels % old.in_channels:
        raise ValueError(f"cannot widen conv_in from {old.in_channels} to {in_channels} channels")
    factor = in_channels // old.in_channels
    new = torch.nn.Conv2d(in_channels, old.out_channels, old.kernel_size, old.stride, old.padding,
                          device=old.weight.device, dtype=old.weight.dtype)
    with torch.no_grad():
        new.weight.copy_(old.weight.repeat(1, factor, 1, 1) / factor)
        new.bias.copy_(old.bias)
    unet.conv_in = new
    unet.register_to_config(in_channels=in_channels)
    return unet


# --- training ---------------------------------------------------------------------------------------
@dataclass
class TrainConfig:
    """Fine-tuning options. `init`: a DM-Calib weights root (8-channel UNet) to continue from; else the
    base's `unet/` (4 channels) is widened. Resolution must be a multiple of the VAE factor (8)."""

    base: str | Path | None = None
    out: str | Path = "dmcalib_finetuned"
    init: str | Path | None = None
    steps: int = 1000
    batch_size: int = 2
    lr: float = 3e-5
    weight_decay: float = 1e-2
    resolution: int = 768
    max_scale: float = 2.0
    scale_prob: float = 0.5
    letterbox_prob: float = 0.3
    noise_iterations: int = 6
    noise_discount: float = 0.3
    save_every: int = 500
    seed: int = 0
    device: str = "cpu"
    grad_clip: float = 1.0
    ranges: AngleRanges = DEFAULT_RANGES
    log_every: int = 10
    gradient_checkpointing: bool = False
    bf16_autocast: bool = False  # CUDA: UNet forward/backward under bfloat16 autocast (weights stay float32)

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        for key in ("base", "out", "init"):
            data[key] = None if data[key] is None else str(data[key])
        return data


@dataclass
class TrainSummary:
    out: Path
    steps_done: int
    losses: list[float] = field(default_factory=list)
    checkpoint: Path | None = None

    def to_json(self) -> dict[str, Any]:
        return {"out": str(self.out), "steps_done": self.steps_done, "checkpoint": str(self.checkpoint),
                "first_loss": self.losses[0] if self.losses else None, "last_loss": self.losses[-1] if self.losses else None}


def _load_training_unet(config: TrainConfig, base_root: Path) -> Any:
    from calib.sd_components import (
        CALIB_UNET_SUBFOLDERS,
        CheckpointError,
        find_unet_dir,
        load_unet,
        read_config,
    )

    if config.init is not None:
        return load_unet(find_unet_dir(config.init, CALIB_UNET_SUBFOLDERS), 8, 4, what="calibration UNet")
    folder = base_root / "unet"
    if not (folder / "config.json").is_file():
        raise CheckpointError(f"{base_root}: no unet/ in the Stable Diffusion 2.1 base to start from; pass --init DMCALIB_DIR")
    in_ch = read_config(folder).get("in_channels")
    return widen_conv_in(load_unet(folder, in_channels=in_ch, out_channels=4, what="SD 2.1 UNet"), 8)


def _save_checkpoint(unet: Any, out: Path, config: TrainConfig) -> Path:
    """Write OUT/calib/unet atomically (temp folder + rename)."""
    target = out / UNET_SUBFOLDER
    tmp = out / "calib" / ".unet.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    unet.save_pretrained(str(tmp), safe_serialization=True)
    (tmp / "training_config.json").write_text(json.dumps(config.to_json(), indent=1), encoding="utf-8")
    if target.exists():
        shutil.rmtree(target)
    os.replace(tmp, target)
    return target


def _prepare(sample: TrainSample, rng: np.random.Generator, config: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    from calib.image_io import as_rgb_float

    rgb, k = as_rgb_float(sample.image), sample.intrinsics
    if (rgb.shape[1], rgb.shape[0]) != (k.width, k.height):
        k = k.resized_to(rgb.shape[1], rgb.shape[0])
    if config.max_scale > 1.0 and rng.random() < config.scale_prob:
        rgb, k = augment_scale_crop(rgb, k, rng, config.max_scale)
    img, cam, _ = letterbox_sample(rgb, k, config.resolution, rng, config.letterbox_prob, ranges=config.ranges)
    return img, cam


def make_noise_scheduler(scheduler_config: dict[str, Any]) -> Any:
    """A `diffusers.DDPMScheduler` on the base's training schedule, v-prediction."""
    from diffusers import DDPMScheduler

    clean = {k: v for k, v in scheduler_config.items() if not k.startswith("_")}
    clean["prediction_type"] = "v_prediction"
    return DDPMScheduler.from_config(clean)


def encode_pair(vae: Any, images: torch.Tensor, cams: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Frozen-VAE latents: (image latent x 0.18215, Camera-Image latent x scaling_factor), encoder means."""
    import torch

    from calib.dmcalib import IMAGE_LATENT_SCALE

    with torch.no_grad():
        cond = vae.encode(images).latent_dist.mode() * IMAGE_LATENT_SCALE
        target = vae.encode(cams).latent_dist.mode() * vae.config.scaling_factor
    return cond, target


def v_prediction_loss(
    unet: Any, embeds: torch.Tensor, scheduler: Any, cond: torch.Tensor, target: torch.Tensor,
    noise: torch.Tensor, t: torch.Tensor,
) -> torch.Tensor:
    """MSE between unet([noisy target latent, image latent], t) and the v-target of `scheduler`."""
    import torch

    noisy = scheduler.add_noise(target, noise, t)
    v_target = scheduler.get_velocity(target, noise, t)
    pred = unet(torch.cat([noisy, cond], dim=1), t, encoder_hidden_states=embeds.expand(target.shape[0], -1, -1),
                return_dict=False)[0]
    return torch.nn.functional.mse_loss(pred.float(), v_target.float())


def train(
    datasets: Sequence[TrainDataset],
    config: TrainConfig,
    progress: bool = True,
    on_step: Callable[[int, float], None] | None = None,
) -> TrainSummary:
    """Fine-tune the calibration UNet on `datasets`; resumes from OUT/train_state.pt when present.

    Returns the losses of the steps run in this call and the checkpoint folder (OUT/calib/unet).
    Deterministic given `config.seed` on CPU (data order, augmentation, timesteps and noise come
    from seeded generators whose states are saved with the checkpoint).
    """
    import torch
    from tqdm import tqdm

    from calib.sd_components import load_base, prompt_embedding, torch_dtype

    datasets = [d for d in datasets if len(d)]
    if not datasets:
        raise ValueError("no training samples: every dataset is empty")
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(config.device)
    torch.manual_seed(config.seed)
    comps = load_base(config.base, device=device, dtype=torch_dtype("float32"))
    embeds = prompt_embedding(comps.tokenizer, comps.text_encoder, "")
    del comps.text_encoder
    vae = comps.vae.requires_grad_(False)
    noise_scheduler = make_noise_scheduler(comps.scheduler_config)
    num_t = int(noise_scheduler.config.num_train_timesteps)

    state_path = out / STATE_FILE
    resume = state_path.is_file() and (out / UNET_SUBFOLDER / "config.json").is_file()
    if resume:
        from calib.sd_components import load_unet

        unet = load_unet(out / UNET_SUBFOLDER, 8, 4, device="cpu", what="checkpoint UNet")
    else:
        unet = _load_training_unet(config, comps.paths.root)
    unet = unet.to(device).train().requires_grad_(True)
    if config.gradient_checkpointing:
        unet.enable_gradient_checkpointing()
    optimizer = torch.optim.AdamW(unet.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    rng = np.random.default_rng(config.seed)
    gen = torch.Generator("cpu").manual_seed(config.seed)
    step = 0
    if resume:
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        step = int(state["step"])
        rng.bit_generator.state = json.loads(state["numpy_rng"])
        gen.set_state(state["torch_rng"])
        logger.info("resumed %s at step %d", out, step)

    def save() -> Path:
        target = _save_checkpoint(unet, out, config)
        tmp = state_path.with_suffix(".tmp")
        torch.save({"optimizer": optimizer.state_dict(), "step": step, "torch_rng": gen.get_state(),
                    "numpy_rng": json.dumps(rng.bit_generator.state)}, tmp)
        os.replace(tmp, state_path)
        return target

    losses: list[float] = []
    checkpoint = None
    log_path = out / "train_log.jsonl"
    bar = tqdm(total=config.steps, initial=min(step, config.steps), desc="train DM-Calib", disable=not progress)
    while step < config.steps:
        dataset = datasets[int(rng.integers(len(datasets)))]
        picks = rng.integers(len(dataset), size=config.batch_size)
        pairs = [_prepare(dataset.samples[int(i)], rng, config) for i in picks]
        images = torch.from_numpy(np.stack([p[0] for p in pairs])).to(device)
        cams = torch.from_numpy(np.stack([p[1] for p in pairs])).to(device)
        cond, target_latent = encode_pair(vae, images, cams)
        noise = multires_noise(tuple(target_latent.shape), gen, config.noise_iterations, config.noise_discount).to(device)
        t = torch.randint(0, num_t, (target_latent.shape[0],), generator=gen).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.bf16_autocast):
            loss = v_prediction_loss(unet, embeds, noise_scheduler, cond, target_latent, noise, t)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip:
            torch.nn.utils.clip_grad_norm_(unet.parameters(), config.grad_clip)
        optimizer.step()
        step += 1
        value = float(loss.detach())
        losses.append(value)
        bar.update(1)
        bar.set_postfix(loss=f"{value:.4f}", dataset=dataset.name)
        if on_step is not None:
            on_step(step, value)
        if step % max(1, config.log_every) == 0 or step == config.steps:
            with log_path.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps({"step": step, "loss": value, "dataset": dataset.name}) + "\n")
        if step % max(1, config.save_every) == 0 or step == config.steps:
            checkpoint = save()
    bar.close()
    if checkpoint is None and (out / UNET_SUBFOLDER).is_dir():
        checkpoint = out / UNET_SUBFOLDER
    return TrainSummary(out, step, losses, checkpoint)
