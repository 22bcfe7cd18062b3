"""Image random shift: training batches move, geometry moves with them, inference never does."""

import torch

from incom.data.augment import random_shift
from incom.geometry import backproject
from incom.testing import random_batch, small_policy

PAD = 3


def _found_shift(shifted: torch.Tensor, orig: torch.Tensor) -> tuple[int, int]:
    """The (dx, dy) in [0, 2 PAD] whose window of the padded original the interior of ``shifted`` shows."""
    H, W = orig.shape[-2:]
    inner = shifted[..., PAD:H - PAD, PAD:W - PAD]
    hits = [(dx, dy) for dx in range(2 * PAD + 1) for dy in range(2 * PAD + 1)
            if torch.equal(inner, orig[..., dy:dy + H - 2 * PAD, dx:dx + W - 2 * PAD])]
    assert len(hits) == 1, hits
    return hits[0]


def test_shift_moves_each_view_and_its_depth_and_principal_point_together():
    b = random_batch(3, img=20, with_targets=False)
    out = random_shift(b, PAD, torch.Generator().manual_seed(0))
    assert out["images"].shape == b["images"].shape and out["images"].dtype == torch.uint8
    pts = backproject(out["depth"], out["intrinsics"], b["cam_to_base"])
    pts0 = backproject(b["depth"], b["intrinsics"], b["cam_to_base"])
    shifts = set()
    for i in range(3):
        for v in range(2):
            dx, dy = _found_shift(out["images"][i, v], b["images"][i, v])
            shifts.add((dx, dy))
            inner = (slice(PAD, 20 - PAD), slice(PAD, 20 - PAD))
            window = (slice(dy, dy + 20 - 2 * PAD), slice(dx, dx + 20 - 2 * PAD))
            assert torch.equal(out["depth"][i, v][inner], b["depth"][i, v][window])
            # The same pixel content back-projects to the same 3D point: K moved with the pixels.
            torch.testing.assert_close(pts[i, v][inner], pts0[i, v][window], rtol=1e-5, atol=1e-5)
    assert len(shifts) > 1  # views draw their own shifts
    assert torch.equal(b["images"], random_batch(3, img=20, with_targets=False)["images"])  # input untouched


def _seen_images(policy, monkeypatch) -> list[torch.Tensor]:
    seen, encode = [], policy.encode
    monkeypatch.setattr(policy, "encode", lambda batch, *a, **k: seen.append(batch["images"]) or
                        encode(batch, *a, **k))
    return seen


def test_shift_changes_training_images_but_never_inference(monkeypatch):
    b = random_batch(2, S=37, img=28, N=128)
    policy = small_policy("incom", image_shift=PAD)
    seen = _seen_images(policy, monkeypatch)
    policy.train()(b)
    assert not torch.equal(seen[-1], b["images"])
    policy.eval()(b)  # forward in eval mode (a validation loss) does not shift either
    obs = {k: v for k, v in b.items() if k != "actions"}
    policy.predict_action_chunk(obs)
    assert torch.equal(seen[-2], b["images"]) and torch.equal(seen[-1], b["images"])


def test_no_shift_by_default(monkeypatch):
    b = random_batch(2, S=37, img=28, N=128)
    policy = small_policy("incom")
    seen = _seen_images(policy, monkeypatch)
    policy.train()(b)
    assert policy.config.image_shift == 0 and torch.equal(seen[-1], b["images"])
