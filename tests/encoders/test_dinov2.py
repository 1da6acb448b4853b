"""DINOv2: official state-dict layout and Hugging Face folders, against transformers' Dinov2Model."""

from __future__ import annotations

import pytest
import torch

from pijepa_trl.encoders import load_encoder, verify_encoder
from pijepa_trl.encoders.dinov2 import DINOv2Config, DINOv2ViT

transformers = pytest.importorskip("transformers")
TINY = {"dim": 32, "depth": 2, "heads": 2}


def official_keys(depth, *, registers=False, swiglu=False):
    """The key names of a facebookresearch/dinov2 state dict (block_chunks=0)."""
    keys = {
        "cls_token",
        "pos_embed",
        "mask_token",
        "patch_embed.proj.weight",
        "patch_embed.proj.bias",
    }
    keys |= {"norm.weight", "norm.bias"} | ({"register_tokens"} if registers else set())
    ffn = ("mlp.w12", "mlp.w3") if swiglu else ("mlp.fc1", "mlp.fc2")
    for i in range(depth):
        for m in ("norm1", "attn.qkv", "attn.proj", "norm2", *ffn):
            keys |= {f"blocks.{i}.{m}.weight", f"blocks.{i}.{m}.bias"}
        keys |= {f"blocks.{i}.ls1.gamma", f"blocks.{i}.ls2.gamma"}
    return keys


def to_official(hf_state):
    """Independent HF -> official conversion (as the dinov2 conversion script lays it out)."""
    out = {
        "cls_token": hf_state["embeddings.cls_token"],
        "pos_embed": hf_state["embeddings.position_embeddings"],
        "mask_token": hf_state["embeddings.mask_token"],
        "patch_embed.proj.weight": hf_state["embeddings.patch_embeddings.projection.weight"],
        "patch_embed.proj.bias": hf_state["embeddings.patch_embeddings.projection.bias"],
        "norm.weight": hf_state["layernorm.weight"],
        "norm.bias": hf_state["layernorm.bias"],
    }
    if "embeddings.register_tokens" in hf_state:
        out["register_tokens"] = hf_state["embeddings.register_tokens"]
    i = 0
    while f"encoder.layer.{i}.norm1.weight" in hf_state:
        p = f"encoder.layer.{i}."
        for kind in ("weight", "bias"):
            out[f"blocks.{i}.attn.qkv.{kind}"] = torch.cat(
                [hf_state[p + f"attention.{x}_proj.{kind}"] for x in "qkv"], 0
            )
            out[f"blocks.{i}.attn.proj.{kind}"] = hf_state[p + f"attention.o_proj.{kind}"]
            for n in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                if p + f"{n}.{kind}" in hf_state:
                    out[f"blocks.{i}.{n}.{kind}"] = hf_state[p + f"{n}.{kind}"]
            if p + f"mlp.gate_proj.{kind}" in hf_state:
                out[f"blocks.{i}.mlp.w12.{kind}"] = torch.cat(
                    [hf_state[p + f"mlp.gate_proj.{kind}"], hf_state[p + f"mlp.up_proj.{kind}"]], 0
                )
                out[f"blocks.{i}.mlp.w3.{kind}"] = hf_state[p + f"mlp.down_proj.{kind}"]
        out[f"blocks.{i}.ls1.gamma"] = hf_state[p + "layer_scale1.lambda1"]
        out[f"blocks.{i}.ls2.gamma"] = hf_state[p + "layer_scale2.lambda1"]
        i += 1
    return out


def make_hf(tmp_path_factory, *, registers=False, swiglu=False):
    torch.manual_seed(0)
    kw = dict(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, image_size=56, patch_size=14
    )
    if registers:
        model = transformers.Dinov2WithRegistersModel(
            transformers.Dinov2WithRegistersConfig(**kw, num_register_tokens=4)
        )
    else:
        model = transformers.Dinov2Model(transformers.Dinov2Config(**kw, use_swiglu_ffn=swiglu))
    with (
        torch.no_grad()
    ):  # move away from the init (LayerScale 1, zero biases) so every weight matters
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    folder = tmp_path_factory.mktemp("dinov2_hf")
    model.eval().save_pretrained(folder)
    return model, folder


@pytest.fixture(scope="module")
def hf_plain(tmp_path_factory):
    return make_hf(tmp_path_factory)


def hf_tokens(model, x, registers=0):
    with torch.no_grad():
        return model(pixel_values=x).last_hidden_state[:, 1 + registers :]


@pytest.mark.parametrize(
    "variant, name, registers, swiglu",
    [
        ("plain", "dinov2_vits14", 0, False),
        ("swiglu", "dinov2_vitg14", 0, True),
        ("reg", "dinov2_vits14_reg", 4, False),
    ],
)
def test_hf_folder_matches_transformers(tmp_path_factory, variant, name, registers, swiglu):
    model, folder = make_hf(tmp_path_factory, registers=bool(registers), swiglu=swiglu)
    enc = load_encoder(name, folder, **TINY)
    for hw in [(56, 56), (42, 70), (112, 84)]:
        x = torch.randn(2, 3, *hw)
        torch.testing.assert_close(
            enc.backbone(x), hf_tokens(model, x, registers), atol=1e-5, rtol=1e-5
        )


def test_end_to_end_preprocessing_matches(hf_plain):
    model, folder = hf_plain
    enc = load_encoder("dinov2_vits14", folder, **TINY, image_size=(56, 56), layer_norm=False)
    px = torch.randint(0, 256, (3, 56, 56, 3), dtype=torch.uint8)
    x = px.permute(0, 3, 1, 2).float() / 255
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    ref = hf_tokens(model, (x - mean) / std)
    torch.testing.assert_close(enc.encode(px), ref, atol=1e-5, rtol=1e-5)
    normed = load_encoder("dinov2_vits14", folder, **TINY, image_size=(56, 56)).encode(px)
    torch.testing.assert_close(
        normed, torch.nn.functional.layer_norm(ref, (32,)), atol=1e-4, rtol=1e-4
    )


@pytest.mark.parametrize("registers, swiglu", [(False, False), (True, False), (False, True)])
def test_module_has_the_official_layout(registers, swiglu):
    net = DINOv2ViT(
        config=DINOv2Config(
            **TINY, num_registers=4 if registers else 0, ffn="swiglu" if swiglu else "mlp"
        )
    )
    assert set(net.state_dict()) == official_keys(2, registers=registers, swiglu=swiglu)


def test_official_file_matches_transformers(hf_plain, tmp_path):
    model, _ = hf_plain
    official = to_official(model.state_dict())
    assert set(official) == official_keys(2)
    path = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(official, path)
    enc = load_encoder("dinov2_vits14", path, **TINY, image_size=(56, 56))
    x = torch.randn(2, 3, 56, 56)  # the trained grid: no interpolation, so both must agree exactly
    torch.testing.assert_close(enc.backbone(x), hf_tokens(model, x), atol=1e-5, rtol=1e-5)
    # Other sizes: the official (grid + 0.1) / M scale factor gives the right grid, close to HF's resize.
    x = torch.randn(1, 3, 224, 224)
    out = enc.backbone(x)
    assert out.shape == (1, 256, 32) and enc.tokens_shape() == (16, 32)
    assert load_encoder("dinov2_vits14", path, **TINY).tokens_shape() == (256, 32)
    torch.testing.assert_close(out, hf_tokens(model, x), atol=0.5, rtol=0)
    # Training-script variants: module./backbone. prefixes and chunked blocks load too.
    chunked = {
        "module.backbone." + k.replace("blocks.1.", "blocks.0.1."): v for k, v in official.items()
    }
    torch.save({"teacher": chunked}, tmp_path / "wrapped.pth")
    enc2 = load_encoder("dinov2_vits14", tmp_path / "wrapped.pth", **TINY)
    torch.testing.assert_close(enc2.backbone(x), out)


def test_wrong_checkpoints_name_the_keys(hf_plain, tmp_path):
    model, folder = hf_plain
    official = to_official(model.state_dict())
    bad = dict(official)
    del bad["blocks.1.ls2.gamma"]
    bad["head.weight"] = torch.zeros(3)
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(
        ValueError, match=r"missing keys: blocks\.1\.ls2\.gamma.*unexpected keys: head\.weight"
    ):
        load_encoder("dinov2_vits14", tmp_path / "bad.pth", **TINY)
    torch.save(official, tmp_path / "ok.pth")
    with pytest.raises(
        ValueError,
        match=r"wrong shapes: .*attn\.proj\.weight: checkpoint \(32, 32\) vs model \(48, 48\).*in all",
    ):
        load_encoder("dinov2_vits14", tmp_path / "ok.pth", dim=48, depth=2, heads=2)
    with pytest.raises(ValueError, match=r"missing keys: blocks\.2\."):
        load_encoder("dinov2_vits14", tmp_path / "ok.pth", dim=32, depth=3, heads=2)
    with pytest.raises(
        ValueError, match="does not match 'dinov2_vits14'.*dim: folder 32 vs dinov2_vits14 384"
    ):
        load_encoder("dinov2_vits14", folder)
    with pytest.raises(ValueError, match="needs weights"):
        load_encoder("dinov2_vits14")
    with pytest.raises(FileNotFoundError):
        load_encoder("dinov2_vits14", tmp_path / "nope.pth", **TINY)


def test_weights_are_checked_without_building_the_model(hf_plain, tmp_path, construction_devices):
    """``verify_encoder`` (the commands' check before any work) refuses what loading would,
    from the checkpoint's keys and shapes alone: the model it compares with is on the meta
    device, so no weights are built or read."""
    model, folder = hf_plain
    official = to_official(model.state_dict())
    torch.save(official, tmp_path / "ok.pth")
    bad = dict(official)
    del bad["blocks.1.ls2.gamma"]
    torch.save(bad, tmp_path / "bad.pth")
    devices = construction_devices(DINOv2ViT)
    verify_encoder("weights", "dinov2_vits14", tmp_path / "ok.pth", **TINY)
    verify_encoder("weights", "dinov2_vits14", folder, **TINY)  # its config.json fits
    for path, options, expected in (
        ("bad.pth", TINY, r"missing keys: blocks\.1\.ls2\.gamma"),
        (
            "ok.pth",
            {**TINY, "dim": 48},
            r"wrong shapes: .*checkpoint \(32, 32\) vs model \(48, 48\)",
        ),
    ):
        with pytest.raises(ValueError, match=r"^weights: .*" + expected):
            verify_encoder("weights", "dinov2_vits14", tmp_path / path, **options)
    with pytest.raises(ValueError, match=r"^weights: .*dim: folder 32 vs dinov2_vits14 384"):
        verify_encoder("weights", "dinov2_vits14", folder)
    assert devices and set(devices) == {"meta"}
