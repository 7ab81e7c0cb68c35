"""Tiny random Stable Diffusion / DM-Calib parts for tests, saved in the released folder layouts.

Nothing is downloaded: the CLIP tokenizer is built from a vocabulary written here, the models are
randomly initialised from small configs (seeded). Shared by the calibration and depth tests.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import torch

#: The Stable Diffusion 2.1 scheduler config (scheduler/scheduler_config.json of the base).
SD21_SCHEDULER_CONFIG: dict[str, Any] = {
    "_class_name": "DDIMScheduler",
    "_diffusers_version": "0.8.0",
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "beta_start": 0.00085,
    "clip_sample": False,
    "num_train_timesteps": 1000,
    "prediction_type": "v_prediction",
    "set_alpha_to_one": False,
    "skip_prk_steps": True,
    "steps_offset": 1,
    "trained_betas": None,
}

TEXT_DIM = 32


def tiny_unet(in_channels: int = 8, out_channels: int = 4, seed: int = 0, cross_attention_dim: int = TEXT_DIM):
    """A 2-level UNet2DConditionModel (latent side must be even), SD-2.1-like block types."""
    from diffusers import UNet2DConditionModel

    torch.manual_seed(seed)
    return UNet2DConditionModel(
        sample_size=8,
        in_channels=in_channels,
        out_channels=out_channels,
        block_out_channels=(8, 16),
        layers_per_block=1,
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        cross_attention_dim=cross_attention_dim,
        attention_head_dim=(2, 4),
        norm_num_groups=4,
        use_linear_projection=True,
    ).eval()


def tiny_vae(seed: int = 0):
    """An AutoencoderKL with 4 levels (downsampling factor 8, like SD 2.1), 4 latent channels."""
    from diffusers import AutoencoderKL

    torch.manual_seed(seed)
    return AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(4, 4, 8, 8),
        layers_per_block=1,
        latent_channels=4,
        norm_num_groups=4,
        sample_size=64,
        scaling_factor=0.18215,
    ).eval()


def tiny_text_encoder(seed: int = 0, vocab_size: int = 64):
    from transformers import CLIPTextConfig, CLIPTextModel

    torch.manual_seed(seed)
    config = CLIPTextConfig(
        vocab_size=vocab_size,
        hidden_size=TEXT_DIM,
        intermediate_size=37,
        num_hidden_layers=2,
        num_attention_heads=4,
        max_position_embeddings=77,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
        projection_dim=TEXT_DIM,
    )
    return CLIPTextModel(config).eval()


def write_tiny_tokenizer(folder: str | Path) -> Path:
    """A CLIPTokenizer (vocab.json + merges.txt + configs) over lowercase letters, saved in `folder`."""
    from transformers import CLIPTokenizer

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for letter in "abcdefghijklmnopqrstuvwxyz":
        vocab[letter] = len(vocab)
        vocab[letter + "</w>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab), encoding="utf-8")
    (folder / "merges.txt").write_text("#version: 0.2\n", encoding="utf-8")
    tokenizer = CLIPTokenizer(
        str(folder / "vocab.json"), str(folder / "merges.txt"),
        unk_token="<|endoftext|>", bos_token="<|startoftext|>", eos_token="<|endoftext|>", pad_token="<|endoftext|>",
        model_max_length=77,
    )
    tokenizer.save_pretrained(str(folder))
    return folder


def write_base(folder: str | Path, layout: str = "diffusers", seed: int = 0, skip: tuple[str, ...] = ()) -> Path:
    """Save a tiny SD 2.1 base (vae, text_encoder, tokenizer, scheduler) and return the folder to pass as `base`.

    layout: "diffusers" (parts directly in `folder`), "hf_cache" (`folder/models--sd2-community--
    stable-diffusion-2-1/snapshots/<rev>/`, `folder` returned) or "modelscope"
    (`folder/AI-ModelScope/stable-diffusion-2-1/`, `folder` returned). `skip` omits parts (e.g. "scheduler").
    """
    folder = Path(folder)
    if layout == "diffusers":
        model_dir = folder
    elif layout == "hf_cache":
        model_dir = folder / "models--sd2-community--stable-diffusion-2-1" / "snapshots" / ("0" * 40)
    elif layout == "modelscope":
        model_dir = folder / "AI-ModelScope" / "stable-diffusion-2-1"
    else:
        raise ValueError(layout)
    model_dir.mkdir(parents=True, exist_ok=True)
    (model_dir / "model_index.json").write_text(json.dumps({"_class_name": "StableDiffusionPipeline"}), encoding="utf-8")
    if "vae" not in skip:
        tiny_vae(seed).save_pretrained(str(model_dir / "vae"), safe_serialization=True)
    if "text_encoder" not in skip:
        tiny_text_encoder(seed).save_pretrained(str(model_dir / "text_encoder"), safe_serialization=True)
    if "tokenizer" not in skip:
        write_tiny_tokenizer(model_dir / "tokenizer")
    if "scheduler" not in skip:
        (model_dir / "scheduler").mkdir(exist_ok=True)
        (model_dir / "scheduler" / "scheduler_config.json").write_text(json.dumps(SD21_SCHEDULER_CONFIG), encoding="utf-8")
    return folder


def save_unet(unet, folder: str | Path, fmt: str = "safetensors") -> Path:
    """Save `unet` as config.json + weights: fmt "safetensors" (diffusers), "bin" or "pth" (plain state dict)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "safetensors":
        unet.save_pretrained(str(folder), safe_serialization=True)
    else:
        unet.save_config(str(folder))
        torch.save(unet.state_dict(), folder / f"diffusion_pytorch_model.{fmt}")
    return folder


def write_weights_root(folder: str | Path, subfolder: str = "calib/unet", unet=None, fmt: str = "safetensors", seed: int = 0) -> Path:
    """A DM-Calib weights root holding `unet` (default: tiny 8-channel) under `subfolder`; returns the root."""
    folder = Path(folder)
    save_unet(unet if unet is not None else tiny_unet(seed=seed), folder / subfolder, fmt)
    return folder


class MarkerPickle:
    """Unpickling this object would create `path` (a stand-in for a malicious checkpoint)."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def write_malicious_checkpoint(path: str | Path, marker: str | Path) -> Path:
    """A torch checkpoint whose loading with full unpickling would create `marker`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"weight": MarkerPickle(marker)}, path)
    return path


@contextlib.contextmanager
def torch_single_thread():
    """Run torch on one thread (tiny models on a busy 2-core CI box are faster without thread contention)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
