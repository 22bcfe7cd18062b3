import json

import h5py
import matplotlib
import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch
from viz_synthetic import demo_image, synthetic_eval

from incom import cli, viz
from incom.layout import COBOT_MAGIC, FETCH

matplotlib.use("Agg")


def _png(path, min_side=100):
    img = plt.imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) >= min_side
    assert img[..., :3].std() > 0.01  # not a blank canvas
    return img


@pytest.fixture(scope="module")
def tiny_policy():
    from incom.policies.base import policy_class
    torch.manual_seed(0)
    return policy_class("incom").from_preset("tiny").eval()


@pytest.fixture(scope="module")
def tiny_policy_dir(tiny_policy, tmp_path_factory):
    return tiny_policy.save(tmp_path_factory.mktemp("pol") / "policy")


@pytest.fixture(scope="module")
def vision(tiny_policy):
    return tiny_policy.vision


def test_segments_hand_made():
    assert viz.segments([0, 1, 1, 0, 1]) == [(1, 3), (4, 5)]
    assert viz.segments([1, 1, 1]) == [(0, 3)]
    assert viz.segments([0, 0]) == []


def test_motion_segments_fetch_ignores_gripper_and_small_motion():
    a = np.zeros((9, 13))
    a[:, 7] = 1.0  # open gripper target every step
    a[0:3, 11] = 0.5
    a[2, 12] = 0.3  # yaw overlaps the last drive step
    a[3:6, 0:7] = 0.2
    a[7, 0] = 0.01  # below the arm threshold
    segs = viz.motion_segments(a, FETCH)
    assert segs == {"base": [(0, 3)], "arm": [(3, 6)]}


def test_motion_segments_absolute_arm_uses_differences():
    a = np.zeros((6, 16))
    a[:, 0] = [0.5, 0.5, 0.8, 1.1, 1.1, 1.1]  # held, moved at steps 2-3, held
    a[:, 14] = [0, 0, 0, 0, 0.2, 0]
    assert viz.motion_segments(a, COBOT_MAGIC) == {"base": [(4, 5)], "arm": [(2, 4)]}


def test_motion_segments_wrong_width():
    with pytest.raises(ValueError, match=r"\(T, 13\)"):
        viz.motion_segments(np.zeros((4, 7)), FETCH)


def test_scale_weights_cli_writes_png(tmp_path):
    ev = tmp_path / "pick.json"
    ev.write_text(json.dumps(synthetic_eval(episodes=2)))
    out = tmp_path / "w.png"
    assert cli.main(["plot", "scale-weights", "--eval", str(ev), "--episode", "1", "--out", str(out)]) == 0
    _png(out)


def test_scale_weights_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        viz.load_episode(tmp_path / "missing.json")
    ev = tmp_path / "pick.json"
    ev.write_text(json.dumps(synthetic_eval(episodes=2)))
    with pytest.raises(ValueError, match="episode index 2 out of range.*2 episodes"):
        viz.load_episode(ev, 2)
    ev.write_text(json.dumps(synthetic_eval(policy="dp", with_weights=False)))
    with pytest.raises(ValueError, match="episode 0 has no 'scale_weights'.*'dp'.*not an InCoM run"):
        viz.load_episode(ev, 0)
    result = synthetic_eval()
    result["episodes"][0]["actions"] = result["episodes"][0]["actions"][:-1]
    ev.write_text(json.dumps(result))
    with pytest.raises(ValueError, match="field 'actions'"):
        viz.load_episode(ev, 0)


def test_query_patches_centre_and_off_border():
    for g in (8, 16):
        q = viz.query_patches(g)
        assert len(set(q)) == 5 and q[0] == (g // 2, g // 2)
        assert all(0 < r < g - 1 and 0 < c < g - 1 for r, c in q)


def test_attention_maps_are_distributions_and_differ_by_depth(vision):
    maps, queries = viz.attention_maps(vision, demo_image(112))
    g = vision.grid
    assert maps.shape == (3, 5, g, g) and queries == viz.query_patches(g)
    np.testing.assert_allclose(maps.reshape(3, 5, -1).sum(-1), 1.0, atol=1e-5)
    assert (maps >= 0).all()
    assert np.abs(maps[0] - maps[2]).max() > 1e-3  # shallow and deep rows are different maps


def test_patch_attention_restores_state_and_checks_queries(vision):
    base = vision.backbone.get_base_model() if hasattr(vision.backbone, "get_base_model") else vision.backbone
    before = base.config._attn_implementation
    vision.train()
    images = torch.from_numpy(demo_image(112)).permute(2, 0, 1)[None]
    out = vision.patch_attention(images.repeat(2, 1, 1, 1), [0, 5])
    assert out.shape == (3, 2, 2, vision.grid ** 2)
    assert base.config._attn_implementation == before and vision.training
    vision.eval()
    with pytest.raises(ValueError, match="query_patches"):
        vision.patch_attention(images, [vision.grid ** 2])


def test_patch_attention_through_lora_wrapper():
    from incom.model.vision import VisionConfig, VisionEncoder
    torch.manual_seed(0)
    enc = VisionEncoder(VisionConfig(num_layers=2, levels=(1, 1, 2), finetune="lora"))
    images = torch.from_numpy(demo_image(112)).permute(2, 0, 1)[None]
    maps = enc.patch_attention(images, [0, 10, 20])
    torch.testing.assert_close(maps.sum(-1), torch.ones(3, 1, 3))
    torch.testing.assert_close(maps[0], maps[1])  # same layer twice -> same map
    assert enc.backbone.get_base_model().config._attn_implementation != "eager"


def test_attention_cli_from_run_and_h5(tmp_path, tiny_policy_dir):
    h5 = tmp_path / "demo.h5"
    with h5py.File(h5, "w") as f:
        f[viz.H5_HEAD_RGB] = np.stack([demo_image(128)] * 2)
    out = tmp_path / "att.png"
    assert cli.main(["plot", "attention", "--run", str(tiny_policy_dir), "--image", str(h5),
                     "--out", str(out)]) == 0
    _png(out, min_side=300)


def test_load_image_png_and_bad_inputs(tmp_path):
    png = tmp_path / "x.png"
    plt.imsave(png, demo_image(64))
    img = viz.load_image(png)
    assert img.shape == (64, 64, 3) and img.dtype == np.uint8
    np.testing.assert_allclose(img.astype(int), demo_image(64).astype(int), atol=1)
    with pytest.raises(ValueError, match="no such image file"):
        viz.load_image(tmp_path / "none.png")
    h5 = tmp_path / "bad.h5"
    with h5py.File(h5, "w") as f:
        f["traj_0/obs/agent/qpos"] = np.zeros((2, 3))
    with pytest.raises(ValueError, match="no dataset 'traj_0/obs/sensor_data/fetch_head/rgb'"):
        viz.load_image(h5)
    with pytest.raises(ValueError, match="exactly one of --run and --preset"):
        viz.load_vision(None, None)


def test_success_from_eval_and_tables_json(tmp_path):
    files = []
    for name, res in (("a", synthetic_eval("pick", "incom", run="runs/full")),
                      ("b", synthetic_eval("pick", "incom", (0.1, 0.2, 0.3), run="runs/no_idppm"))):
        files.append(tmp_path / f"{name}.json")
        files[-1].write_text(json.dumps(res))
    tables = tmp_path / "tables.json"
    tables.write_text(json.dumps({"rows": [{"method": "DP", "task": "pick", "mean": 0.4, "std": 0.05},
                                           {"method": "DP", "task": "place", "mean": 0.5, "std": 0.0}]}))
    rows = viz.success_rows([*files, tables])
    assert [r["method"] for r in rows] == ["incom (full)", "incom (no_idppm)", "DP", "DP"]
    assert rows[1]["mean"] == pytest.approx(0.2)
    out = tmp_path / "s.png"
    assert cli.main(["plot", "success", "--results", *map(str, [*files, tables]), "--out", str(out)]) == 0
    _png(out)


def test_success_bad_inputs(tmp_path):
    bad = tmp_path / "t.json"
    bad.write_text(json.dumps({"rows": [{"method": "DP", "task": "pick", "mean": 40.0, "std": 5.0}]}))
    with pytest.raises(ValueError, match="row 0 field 'mean' = 40.0 is not a fraction"):
        viz.success_rows([bad])
    bad.write_text(json.dumps({"rows": [{"method": "DP", "mean": 0.4, "std": 0.1}]}))
    with pytest.raises(ValueError, match=r"row 0 lacks field\(s\) \['task'\]"):
        viz.success_rows([bad])
    bad.write_text(json.dumps({"hello": 1}))
    with pytest.raises(ValueError, match="neither an eval result"):
        viz.success_rows([bad])
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        viz.success_rows([bad])
