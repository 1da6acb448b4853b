"""V-JEPA 2: official vitl.pt layout and Hugging Face folders, against transformers' VJEPA2Model."""

from __future__ import annotations

import pytest
import torch

from pijepa_trl.encoders import load_encoder, verify_encoder
from pijepa_trl.encoders.vjepa2 import VJEPA2Config, VJEPA2ViT

transformers = pytest.importorskip("transformers")
TINY = {"dim": 48, "depth": 2, "heads": 2, "image_size": (64, 64)}


def official_keys(depth):
    keys = {"patch_embed.proj.weight", "patch_embed.proj.bias", "norm.weight", "norm.bias"}
    for i in range(depth):
        for m in ("norm1", "attn.qkv", "attn.proj", "norm2", "mlp.fc1", "mlp.fc2"):
            keys |= {f"blocks.{i}.{m}.weight", f"blocks.{i}.{m}.bias"}
    return keys


def to_official(hf_state):
    """Independent HF -> official encoder conversion (the inverse of transformers' conversion script)."""
    out = {
        "patch_embed.proj.weight": hf_state["encoder.embeddings.patch_embeddings.proj.weight"],
        "patch_embed.proj.bias": hf_state["encoder.embeddings.patch_embeddings.proj.bias"],
        "norm.weight": hf_state["encoder.layernorm.weight"],
        "norm.bias": hf_state["encoder.layernorm.bias"],
    }
    i = 0
    while f"encoder.layer.{i}.norm1.weight" in hf_state:
        p = f"encoder.layer.{i}."
        for kind in ("weight", "bias"):
            out[f"blocks.{i}.attn.qkv.{kind}"] = torch.cat(
                [hf_state[p + f"attention.{x}.{kind}"] for x in ("query", "key", "value")], 0
            )
            out[f"blocks.{i}.attn.proj.{kind}"] = hf_state[p + f"attention.proj.{kind}"]
            for n in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                out[f"blocks.{i}.{n}.{kind}"] = hf_state[p + f"{n}.{kind}"]
        i += 1
    return out


@pytest.fixture(scope="module")
def hf_model(tmp_path_factory):
    torch.manual_seed(0)
    cfg = transformers.VJEPA2Config(
        hidden_size=48,
        num_hidden_layers=2,
        num_attention_heads=2,
        crop_size=64,
        frames_per_clip=4,
        pred_hidden_size=16,
        pred_num_hidden_layers=1,
        pred_num_attention_heads=2,
    )
    model = transformers.VJEPA2Model(cfg).eval()
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    folder = tmp_path_factory.mktemp("vjepa2_hf")
    model.save_pretrained(folder)
    return model, folder


def hf_tokens(model, x):
    with torch.no_grad():  # (B, T, C, H, W); one frame is repeated into a tubelet by HF as well
        return model(pixel_values_videos=x, skip_predictor=True).last_hidden_state


def test_module_has_the_official_layout():
    assert set(
        VJEPA2ViT(config=VJEPA2Config(dim=48, depth=2, heads=2)).state_dict()
    ) == official_keys(2)


def test_hf_folder_matches_transformers(hf_model):
    model, folder = hf_model
    enc = load_encoder("vjepa2_vitl", folder, **TINY)
    assert enc.tokens_shape() == (16, 48)
    x = torch.randn(2, 3, 64, 64)
    torch.testing.assert_close(enc.backbone(x), hf_tokens(model, x[:, None]), atol=1e-5, rtol=1e-5)
    clip = torch.randn(2, 4, 3, 64, 64)  # two tubelets: the frame axis of the RoPE is exercised
    torch.testing.assert_close(
        enc.backbone(clip.permute(0, 2, 1, 3, 4)), hf_tokens(model, clip), atol=1e-5, rtol=1e-5
    )


def test_official_checkpoint_matches_transformers(hf_model, tmp_path):
    model, _ = hf_model
    enc_state = to_official(model.state_dict())
    assert set(enc_state) == official_keys(2)
    wrapped = {"module.backbone." + k: v for k, v in enc_state.items()}
    wrapped["module.backbone.pos_embed"] = torch.zeros(
        1, 16, 48
    )  # present in some files, unused with RoPE
    target = {k: v + 1 for k, v in wrapped.items()}
    ckpt = {
        "encoder": wrapped,
        "target_encoder": target,
        "predictor": {"x": torch.zeros(1)},
        "epoch": 3,
    }
    path = tmp_path / "vitl.pt"
    torch.save(ckpt, path)
    enc = load_encoder("vjepa2_vitl", path, **TINY, layer_norm=False)
    px = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    x = px.permute(0, 3, 1, 2).float() / 255
    x = (x - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / torch.tensor(
        [0.229, 0.224, 0.225]
    ).view(1, 3, 1, 1)
    torch.testing.assert_close(enc.encode(px), hf_tokens(model, x[:, None]), atol=1e-5, rtol=1e-5)
    ema = load_encoder("vjepa2_vitl", path, **TINY, checkpoint_key="target_encoder")
    assert not torch.allclose(ema.encode(px), enc.encode(px), atol=1e-3)
    # default resolution: 256 x 256 -> 16 x 16 tokens
    assert load_encoder("vjepa2_vitl", path, dim=48, depth=2, heads=2).tokens_shape() == (256, 48)


def test_wrong_checkpoints_name_the_keys(hf_model, tmp_path):
    model, folder = hf_model
    enc_state = to_official(model.state_dict())
    torch.save({"target_encoder": enc_state}, tmp_path / "no_encoder.pt")
    with pytest.raises(ValueError, match=r"top-level key 'encoder'.*target_encoder"):
        load_encoder("vjepa2_vitl", tmp_path / "no_encoder.pt", **TINY)
    bad = dict(enc_state)
    del bad["blocks.0.attn.qkv.bias"]
    bad["blocks.0.ls1.gamma"] = torch.ones(48)
    torch.save({"encoder": bad}, tmp_path / "bad.pt")
    with pytest.raises(
        ValueError,
        match=r"missing keys: blocks\.0\.attn\.qkv\.bias.*unexpected keys: blocks\.0\.ls1",
    ):
        load_encoder("vjepa2_vitl", tmp_path / "bad.pt", **TINY)
    torch.save({"encoder": enc_state}, tmp_path / "ok.pt")
    with pytest.raises(
        ValueError,
        match=r"wrong shapes: .*mlp\.fc1\.weight: checkpoint \(192, 48\) vs model \(96, 48\)",
    ):
        load_encoder("vjepa2_vitl", tmp_path / "ok.pt", **TINY, mlp_ratio=2.0)
    with pytest.raises(
        ValueError, match="does not match 'vjepa2_vitl'.*depth: folder 2 vs vjepa2_vitl 24"
    ):
        load_encoder("vjepa2_vitl", folder, dim=48, heads=2)


def test_weights_are_checked_without_building_the_model(hf_model, tmp_path, construction_devices):
    """``verify_encoder`` refuses what loading would, comparing keys and shapes with the
    architecture on the meta device (no weights built or read)."""
    model, folder = hf_model
    enc_state = to_official(model.state_dict())
    torch.save({"encoder": enc_state}, tmp_path / "ok.pt")
    torch.save({"target_encoder": enc_state}, tmp_path / "no_encoder.pt")
    devices = construction_devices(VJEPA2ViT)
    verify_encoder("weights", "vjepa2_vitl", tmp_path / "ok.pt", **TINY)
    verify_encoder("weights", "vjepa2_vitl", folder, **TINY)
    for path, options, expected in (
        ("no_encoder.pt", TINY, r"top-level key 'encoder'.*target_encoder"),
        (
            "ok.pt",
            {**TINY, "mlp_ratio": 2.0},
            r"wrong shapes: .*checkpoint \(192, 48\) vs model \(96, 48\)",
        ),
    ):
        with pytest.raises(ValueError, match=r"^weights: .*" + expected):
            verify_encoder("weights", "vjepa2_vitl", tmp_path / path, **options)
    assert devices and set(devices) == {"meta"}
