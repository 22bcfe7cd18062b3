import torch

from incom.geometry import backproject, camera_rig, fuse_views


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
