import pytest
import torch

from incom.geometry import camera_rig
from incom.model.vision import VisionConfig, VisionEncoder

TINY = {"hidden_size": 48, "num_layers": 3, "num_heads": 2, "image_size": 56, "levels": (1, 2, 3)}


def test_levels_and_global_token_shapes():
    enc = VisionEncoder(VisionConfig(**TINY, finetune="full"))
    images = torch.randint(0, 256, (2, 3, 3, 40, 40), dtype=torch.uint8)  # resized to 56 inside
    levels, v_global = enc(images)
    assert [lvl.shape for lvl in levels] == [(2, 3 * 16, 48)] * 3
    assert v_global.shape == (2, 48)
    assert not torch.allclose(levels[0], levels[2])


def test_rslora_wraps_every_linear_layer_and_freezes_the_rest():
    enc = VisionEncoder(VisionConfig(**TINY, finetune="lora"))
    lora_modules = {n.rsplit(".", 2)[0] for n, _ in enc.named_parameters() if "lora_A" in n}
    for name in ("q_proj", "k_proj", "v_proj", "o_proj", "fc1", "fc2"):
        assert sum(name in m for m in lora_modules) == 3  # one per layer
    trainable = [n for n, p in enc.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    layer = enc.backbone.base_model.model.encoder.layer[0].attention.q_proj
    assert layer.scaling["default"] == pytest.approx(16 / 16 ** 0.5)  # rsLoRA: alpha / sqrt(r)


def test_loads_pretrained_weights_from_a_local_folder(tmp_path):
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(1)
    ref = Dinov2Model(Dinov2Config(hidden_size=48, num_hidden_layers=3, num_attention_heads=2,
                                   intermediate_size=192, image_size=56, patch_size=14))
    ref.save_pretrained(tmp_path)
    enc = VisionEncoder(VisionConfig(**TINY, finetune="frozen", pretrained_path=str(tmp_path)))
    assert torch.equal(enc.backbone.embeddings.cls_token, ref.embeddings.cls_token)
    with pytest.raises(ValueError, match="hidden, layers, patch"):
        VisionEncoder(VisionConfig(**{**TINY, "num_layers": 4, "levels": (1, 2, 4)},
                                   pretrained_path=str(tmp_path)))


def test_patch_positions_back_project_patch_centres():
    enc = VisionEncoder(VisionConfig(**TINY, finetune="full"))  # grid 4x4
    K, cam_to_base = camera_rig(1, 1, 56, 56)
    depth = torch.full((1, 1, 56, 56), 2.0)
    pos = enc.patch_positions(depth, K, cam_to_base, (56, 56))
    assert pos.shape == (1, 16, 3)
    # Patch (row 1, col 1) has centre pixel (21, 21): camera ray ((21-28)/f, (21-28)/f, 1) at depth 2.
    f = K[0, 0, 0, 0]
    cam = torch.tensor([(21 - 28) / f * 2, (21 - 28) / f * 2, 2.0])
    expected = cam_to_base[0, 0, :3, :3] @ cam + cam_to_base[0, 0, :3, 3]
    assert torch.allclose(pos[0, 5], expected, atol=1e-5)
    no_depth = enc.patch_positions(None, K, cam_to_base, (56, 56))
    holes = depth.clone()
    holes[..., :14, :14] = 0  # patch 0 has no valid depth -> fallback distance
    assert torch.allclose(enc.patch_positions(holes, K, cam_to_base, (56, 56))[0, 0], no_depth[0, 0],
                          atol=1e-5)
