import pytest
import torch

from incom import geometry
from incom.geometry import PointSampling, backproject, camera_rig, farthest_points, fuse_views


def test_fused_points_are_back_projected_pixels():
    K, T = camera_rig(1, 2, 16, 16)
    g = torch.Generator().manual_seed(0)
    depth = 0.5 + torch.rand(2, 16, 16, generator=g)
    depth[0, :4] = 0  # invalid rows
    rgb = torch.randint(0, 256, (2, 3, 16, 16), generator=g, dtype=torch.uint8)
    out = fuse_views(depth, K[0], T[0], 100, rgb=rgb, generator=torch.Generator().manual_seed(1))
    full = backproject(depth, K[0], T[0]).reshape(-1, 3)
    valid = (depth > 0).reshape(-1)
    # Every fused point is one of the valid back-projected pixels, with that pixel's colour.
    d = (out["point_cloud"][:, None] - full[valid][None]).norm(dim=-1)  # exact, unlike cdist
    assert out["point_mask"].all() and d.min(1).values.max() < 1e-5
    colours = (rgb.permute(0, 2, 3, 1).reshape(-1, 3).float() / 255)[valid]
    assert torch.allclose(out["point_rgb"], colours[d.argmin(1)])


def test_pads_with_mask_when_few_valid_pixels_and_is_seeded():
    K, T = camera_rig(1, 1, 8, 8)
    depth = torch.zeros(1, 8, 8)
    depth[0, 0, :5] = 1.0
    out = fuse_views(depth, K[0], T[0], 16)
    assert out["point_mask"].sum() == 5 and (out["point_cloud"][5:] == 0).all()
    big = torch.ones(1, 8, 8)
    a = fuse_views(big, K[0], T[0], 10, generator=torch.Generator().manual_seed(3))
    b = fuse_views(big, K[0], T[0], 10, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a["point_cloud"], b["point_cloud"])


def _two_level_frame():
    """A 16x16 view of a floor (z = 0, base frame; rays above the horizon invalid) with a raised patch."""
    K, T = camera_rig(1, 1, 16, 16)
    K, T = K[0], T[0]
    ray = backproject(torch.ones(1, 16, 16), K, T).reshape(-1, 3) - T[0, :3, 3]
    t = -T[0, 2, 3] / ray[:, 2]  # the depth (unit optical z) at which each ray meets z = 0
    depth = torch.where(t > 0, t, torch.zeros(())).reshape(1, 16, 16)
    depth[0, 12:15, 6:9] *= 0.8  # 20 % nearer: a patch above the floor
    return K, T, depth


def test_min_z_and_crop_keep_only_what_they_say():
    K, T, depth = _two_level_frame()
    pts = backproject(depth, K, T).reshape(-1, 3)
    valid = (depth > 0).reshape(-1)
    raised = (pts[:, 2] > 0.05) & valid
    assert 0 < raised.sum() < valid.sum()
    out = fuse_views(depth, K, T, 64, sampling=PointSampling(min_z=0.05))
    kept = out["point_cloud"][out["point_mask"]]
    assert kept.shape[0] == raised.sum() and (kept[:, 2] > 0.05).all()
    box = (float(kept[:, 0].min()) - 0.01, 9.0, -9.0, 9.0, -1.0, 9.0)
    out = fuse_views(depth, K, T, 1000, sampling=PointSampling(crop=box))
    every = fuse_views(depth, K, T, 1000)  # all valid pixels under max_depth
    inside = (every["point_cloud"][every["point_mask"]][:, 0] >= box[0]).sum()
    assert out["point_mask"].sum() == inside and (out["point_cloud"][out["point_mask"]][:, 0] >= box[0]).all()


def test_a_crop_that_leaves_nothing_falls_back_to_every_pixel_with_a_warning():
    K, T, depth = _two_level_frame()
    geometry._warned_crop.clear()
    with pytest.warns(UserWarning, match="leaves no point"):
        out = fuse_views(depth, K, T, 1000, sampling=PointSampling(min_z=5.0))
    assert out["point_mask"].sum() == fuse_views(depth, K, T, 1000)["point_mask"].sum() > 0


def test_voxel_sampler_keeps_one_point_per_voxel_and_fps_spreads():
    K, T, depth = _two_level_frame()
    g = lambda: torch.Generator().manual_seed(0)
    for sampler in ("voxel", "fps"):
        out = fuse_views(depth, K, T, 40, sampling=PointSampling(sampler=sampler, grid=0.1), generator=g())
        kept = out["point_cloud"][out["point_mask"]]
        cells = torch.floor(kept / 0.1).to(torch.int64)
        assert kept.shape[0] == 40 and torch.unique(cells, dim=0).shape[0] == 40, sampler
    a = fuse_views(depth, K, T, 40, sampling=PointSampling(sampler="fps"), generator=g())
    b = fuse_views(depth, K, T, 40, sampling=PointSampling(sampler="fps"), generator=g())
    assert torch.equal(a["point_cloud"], b["point_cloud"])


def test_farthest_points_takes_the_outlier_first():
    pts = torch.cat((torch.rand(50, 3) * 0.1, torch.tensor([[5.0, 0, 0]])))
    assert farthest_points(pts, 2, start=0).tolist() == [0, 50]
    assert farthest_points(pts, 100).shape == (51,)


@pytest.mark.parametrize("bad", [{"sampler": "random"}, {"crop": (0, 1, 0, 1, 1, 0)}, {"crop": (0, 1)},
                                 {"grid": 0.0}])
def test_bad_point_sampling_is_refused(bad):
    with pytest.raises(ValueError, match="PointSampling"):
        PointSampling(**bad)
