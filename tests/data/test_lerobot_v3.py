import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from incom.data.lerobot_v3 import LeRobotDataset
from incom.geometry import backproject
from incom.testing.lerobot import write_synthetic_dataset

H, TP = 3, 4


@pytest.fixture(scope="module", params=["video", "array"])
def synthetic(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"lerobot_{request.param}")
    eps = write_synthetic_dataset(root, lengths=[5, 7, 6], depth=request.param, episodes_per_file=2)
    return root, eps


def test_layout_on_disk_is_lerobot_v3(synthetic):
    root, _ = synthetic
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert (sorted(p.name for p in (root / "data/chunk-000").iterdir())
            == ["file-000.parquet", "file-001.parquet"])
    assert (root / "videos/observation.images.cam_high/chunk-000/file-001.mp4").is_file()
    eps = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert eps[1]["videos/observation.images.cam_high/from_timestamp"] == pytest.approx(0.5)  # 2nd in file


def test_exact_values_back_for_every_frame(synthetic):
    root, eps = synthetic
    ds = LeRobotDataset(root, history=H, horizon=TP, n_points=128)
    assert (len(ds), ds.action_dim, ds.proprio_dim) == (18, 16, 14)
    assert ds.cameras == ("cam_high", "cam_left_wrist") and ds.robot_type == "cobot_magic"
    i = 0
    for e, ep in enumerate(eps):
        L = len(ep["action"])
        for t in range(L):
            item = ds[i]
            i += 1
            assert (item["episode_index"].item(), item["step"].item()) == (e, t)
            np.testing.assert_array_equal(item["proprio"].numpy(), ep["state"][t])
            for v, cam in enumerate(ds.cameras):
                # libx264rgb crf 0 / ffv1: lossless, so the tolerance is zero.
                np.testing.assert_array_equal(item["images"][v].permute(1, 2, 0).numpy(),
                                              ep["images"][cam][t])
                np.testing.assert_array_equal(item["depth"][v].numpy(),
                                              ep["depth_mm"][cam][t].astype(np.float32) / 1000)
                np.testing.assert_array_equal(item["cam_to_base"][v].numpy(), ep["cam_to_base"][cam][t])
            n_real = min(TP, L - t)
            np.testing.assert_array_equal(item["actions"][:n_real].numpy(), ep["action"][t:t + n_real])
            assert item["action_mask"].tolist() == [k < n_real for k in range(TP)]
            n_past = min(H, t)
            assert item["history_mask"].tolist() == [k >= H - n_past for k in range(H)]
            if n_past:
                np.testing.assert_array_equal(item["action_history"][H - n_past:].numpy(),
                                              ep["action"][t - n_past:t])
            assert item["point_cloud"].shape == (128, 3) and item["point_mask"].all()


def test_points_fused_from_depth_are_backprojected_pixels_with_their_colours(synthetic):
    root, _ = synthetic
    item = LeRobotDataset(root, n_points=64)[3]
    pix = backproject(item["depth"], item["intrinsics"], item["cam_to_base"]).reshape(-1, 3)
    colours = item["images"].permute(0, 2, 3, 1).reshape(-1, 3).float() / 255
    dist, idx = (item["point_cloud"][:, None] - pix[None]).norm(dim=-1).min(1)
    assert dist.max() < 1e-5
    torch.testing.assert_close(item["point_rgb"], colours[idx])


def test_stats_match_numpy(synthetic):
    root, eps = synthetic
    stats = LeRobotDataset(root).stats()
    acts = np.concatenate([ep["action"] for ep in eps])
    states = np.concatenate([ep["state"] for ep in eps]).astype(np.float64)
    np.testing.assert_array_equal(stats["action_low"], acts.min(0))
    np.testing.assert_array_equal(stats["action_high"], acts.max(0))
    np.testing.assert_allclose(stats["proprio_mean"], states.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["proprio_std"], states.std(0), rtol=1e-4)


def test_camera_subset_and_unknown_camera(synthetic):
    root, eps = synthetic
    ds = LeRobotDataset(root, cameras=["cam_left_wrist"])
    assert ds[0]["images"].shape == (1, 3, 32, 32)
    np.testing.assert_array_equal(ds[0]["images"][0].permute(1, 2, 0).numpy(),
                                  eps[0]["images"]["cam_left_wrist"][0])
    with pytest.raises(ValueError, match="cam_nope"):
        LeRobotDataset(root, cameras=["cam_nope"])


def test_no_depth_dataset_has_images_but_no_points(tmp_path):
    write_synthetic_dataset(tmp_path, lengths=[4], depth=None)
    item = LeRobotDataset(tmp_path)[0]
    assert "images" in item and "point_cloud" not in item and "depth" not in item


def _break(root, what):
    if what == "info":
        (root / "meta/info.json").write_text("{not json")
    elif what == "data":
        (root / "data/chunk-000/file-001.parquet").unlink()
    elif what == "video":
        (root / "videos/observation.images.cam_high/chunk-000/file-000.mp4").write_bytes(b"junk")
    elif what == "nan":
        path = root / "data/chunk-000/file-000.parquet"
        t = pq.read_table(path)
        acts = np.array(t.column("action").to_pylist(), dtype=np.float32)
        acts[2, 3] = np.nan
        from incom.testing.lerobot import list_array
        pq.write_table(t.set_column(t.column_names.index("action"), "action", list_array(acts)), path)


@pytest.mark.parametrize("what, needle", [("info", "info.json"), ("data", "missing data file"),
                                          ("video", "file-000.mp4"), ("nan", "episode 0: field 'action'")])
def test_broken_datasets_raise_value_errors_naming_the_problem(tmp_path, what, needle):
    write_synthetic_dataset(tmp_path, lengths=[4, 4, 4], depth=None)
    _break(tmp_path, what)
    with pytest.raises(ValueError, match=needle):
        LeRobotDataset(tmp_path)[0]
