"""Finding, checking and safely loading the Stable Diffusion 2.1 / DM-Calib parts (tiny models)."""
# ruff: noqa: E402  (imports follow the importorskip guards)

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from calib import sd_components as sdc
from tests import dm_tiny


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    with dm_tiny.torch_single_thread():
        yield


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    return dm_tiny.write_base(tmp_path_factory.mktemp("base"), "diffusers")


@pytest.mark.parametrize("layout", ["diffusers", "hf_cache", "modelscope"])
def test_every_base_layout_resolves(tmp_path, layout):
    root = dm_tiny.write_base(tmp_path, layout)
    paths = sdc.resolve_base(root)
    assert (paths.scheduler / "scheduler_config.json").is_file()
    assert paths.vae.parent == paths.root and paths.tokenizer.name == "tokenizer"
    if layout == "hf_cache":
        assert paths.root.parent.name == "snapshots"


def test_load_base_and_empty_prompt_embedding(base_dir):
    comps = sdc.load_base(base_dir)
    assert comps.tokenizer("", padding="do_not_pad").input_ids == [0, 1]  # BOS + EOS only
    emb = sdc.prompt_embedding(comps.tokenizer, comps.text_encoder, "")
    assert tuple(emb.shape) == (1, 2, dm_tiny.TEXT_DIM)
    assert not any(p.requires_grad for p in comps.vae.parameters())
    scheduler = sdc.make_ddim_scheduler(comps.scheduler_config)
    scheduler.set_timesteps(20)
    assert scheduler.config.prediction_type == "v_prediction"
    assert scheduler.timesteps.tolist() == list(range(951, 0, -50))  # "leading" spacing + steps_offset 1


def test_missing_scheduler_is_a_clear_error(tmp_path):
    root = dm_tiny.write_base(tmp_path, "diffusers", skip=("scheduler",))
    with pytest.raises(sdc.CheckpointError, match="scheduler/scheduler_config.json.*sd2-community"):
        sdc.resolve_base(root)


def test_base_from_environment_and_missing_base(tmp_path, base_dir, monkeypatch):
    monkeypatch.delenv(sdc.BASE_ENV, raising=False)
    with pytest.raises(sdc.CheckpointError, match=sdc.BASE_ENV):
        sdc.resolve_base(None)
    with pytest.raises(sdc.CheckpointError, match="does not exist"):
        sdc.resolve_base(tmp_path / "nowhere")
    monkeypatch.setenv(sdc.BASE_ENV, str(base_dir))
    assert sdc.resolve_base(None).root == base_dir


@pytest.mark.parametrize("subfolder", ["calib/unet", "calib", "calib2"])
def test_every_calibration_unet_layout_resolves(tmp_path, subfolder):
    unet = dm_tiny.tiny_unet(seed=3)
    root = dm_tiny.write_weights_root(tmp_path, subfolder, unet=unet)
    folder = sdc.find_unet_dir(root)
    assert folder == tmp_path / subfolder
    loaded = sdc.load_unet(folder, in_channels=8)
    for (name, a), b in zip(unet.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name


@pytest.mark.parametrize("subfolder", ["depth", "depth_safe"])
def test_depth_unet_layouts_resolve(tmp_path, subfolder):
    root = dm_tiny.write_weights_root(tmp_path, subfolder)
    assert sdc.find_unet_dir(root, sdc.DEPTH_UNET_SUBFOLDERS, "depth UNet") == tmp_path / subfolder
    with pytest.raises(sdc.CheckpointError, match="no calibration UNet.*juneyoung9/DM-Calib"):
        sdc.find_unet_dir(root)


@pytest.mark.parametrize("fmt", ["bin", "pth"])
def test_tensor_only_pickles_load_identically(tmp_path, fmt):
    unet = dm_tiny.tiny_unet(seed=5)
    folder = dm_tiny.save_unet(unet, tmp_path / "calib", fmt)
    loaded = sdc.load_unet(folder)
    for a, b in zip(unet.state_dict().values(), loaded.state_dict().values()):
        assert torch.equal(a, b)


def test_four_channel_unet_is_rejected(tmp_path):
    root = dm_tiny.write_weights_root(tmp_path, "calib/unet", unet=dm_tiny.tiny_unet(in_channels=4))
    with pytest.raises(sdc.CheckpointError, match="in_channels=4.*8 -> 4"):
        sdc.load_unet(sdc.find_unet_dir(root), in_channels=8)


def test_malicious_pickle_is_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "pwned"
    folder = tmp_path / "calib" / "unet"
    dm_tiny.tiny_unet().save_config(str(folder))
    dm_tiny.write_malicious_checkpoint(folder / "diffusion_pytorch_model.bin", marker)
    with pytest.raises(sdc.CheckpointError, match="refused"):
        sdc.load_unet(sdc.find_unet_dir(tmp_path))
    with pytest.raises(sdc.CheckpointError, match="refused"):
        sdc.load_state_dict_file(folder / "diffusion_pytorch_model.bin")
    assert not marker.exists()


def test_state_dict_wrapper_and_bad_files(tmp_path):
    torch.save({"state_dict": {"w": torch.ones(2)}}, tmp_path / "a.pth")
    assert torch.equal(sdc.load_state_dict_file(tmp_path / "a.pth")["w"], torch.ones(2))
    (tmp_path / "b.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(sdc.CheckpointError, match="b.safetensors: not a valid safetensors"):
        sdc.load_state_dict_file(tmp_path / "b.safetensors")
    torch.save([torch.ones(1)], tmp_path / "c.pth")
    with pytest.raises(sdc.CheckpointError, match="not a state dict"):
        sdc.load_state_dict_file(tmp_path / "c.pth")


def test_dtype_names():
    assert sdc.torch_dtype("fp16") is torch.float16
    assert sdc.torch_dtype("bfloat16") is torch.bfloat16
    assert sdc.torch_dtype(None) is torch.float32
    with pytest.raises(ValueError, match="unknown dtype"):
        sdc.torch_dtype("int8")
