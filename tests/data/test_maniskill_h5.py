import pickle

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from incom.batch import BatchSpec, validate_batch
from incom.config import PolicyConfig
from incom.data import ManiSkillH5Dataset, make_dataset
from incom.data.stats import load_stats
from incom.geometry import PointSampling


def test_index_and_dims(demo_h5):
    ds = ManiSkillH5Dataset([demo_h5])
    assert len(ds) == 5 + 12
    assert ds.action_dim == 13 and ds.proprio_dim == 15 + 15 + 7  # tcp pose only: privileged extras dropped
    assert ds.cameras == ("fetch_head", "fetch_hand")


def test_sample_exact_values(demo_h5, synth):
    ds = ManiSkillH5Dataset([demo_h5], history=8, horizon=8, n_points=256)
    s = ds[5 + 3]  # episode 1, step 3
    assert int(s["episode_index"]) == 1 and int(s["step"]) == 3
    np.testing.assert_array_equal(s["actions"].numpy(), synth.action_value(1, np.arange(3, 11), 13))
    assert s["action_mask"].all()
    np.testing.assert_array_equal(s["action_history"][5:].numpy(), synth.action_value(1, np.arange(3), 13))
    assert (s["action_history"][:5] == 0).all()
    np.testing.assert_array_equal(s["history_mask"].numpy(), [False] * 5 + [True] * 3)
    with h5py.File(demo_h5) as f:
        g = f["traj_1/obs"]
        proprio = np.concatenate([g["agent/qpos"][3], g["agent/qvel"][3], g["extra/tcp_pose_wrt_base"][3]])
        np.testing.assert_array_equal(s["proprio"].numpy(), proprio)
        np.testing.assert_array_equal(s["images"][1].numpy(),
                                      g["sensor_data/fetch_hand/rgb"][3].transpose(2, 0, 1))
        np.testing.assert_allclose(s["depth"][0].numpy(),
                                   g["sensor_data/fetch_head/depth"][3, ..., 0] / 1000.0)
    assert_cameras_on_base(s["cam_to_base"])


def assert_cameras_on_base(cam_to_base):
    """Synthetic cameras sit 1.0 / 1.1 m above the base looking along its heading (OpenCV axes)."""
    R = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], np.float32)
    for v, height in enumerate((1.0, 1.1)):
        np.testing.assert_allclose(cam_to_base[v, :3, :3].numpy(), R, atol=1e-5)
        np.testing.assert_allclose(cam_to_base[v, :3, 3].numpy(), [0, 0, height], atol=1e-5)


def test_moved_robot_root_from_env_states_or_default(make_h5):
    root = (-1.0, 0.5, 0.02, 0.7)
    recorded = ManiSkillH5Dataset([make_h5("rec.h5", lengths=(4,), root=root)], n_points=16)
    assert_cameras_on_base(recorded[2]["cam_to_base"])
    path = make_h5("norec.h5", lengths=(4,), root=root, record_root=False)
    q = [np.cos(root[3] / 2), 0, 0, np.sin(root[3] / 2)]
    assert_cameras_on_base(ManiSkillH5Dataset([path], n_points=16,
                                              default_root_pose=[*root[:3], *q])[2]["cam_to_base"])
    with pytest.raises(AssertionError):  # assuming the root at the origin would misplace the cameras
        assert_cameras_on_base(ManiSkillH5Dataset([path], n_points=16)[2]["cam_to_base"])
    mshab = make_h5("mshab.h5", lengths=(4,), root=(-1.0, 0.0, 0.02, 0.0), record_root=False,
                    env_id="PickSubtaskTrain-v0")  # MS-HAB data: ReplicaCAD root, no env_states
    assert_cameras_on_base(ManiSkillH5Dataset([mshab], n_points=16)[2]["cam_to_base"])


def test_window_padding_at_episode_edges(demo_h5, synth):
    ds = ManiSkillH5Dataset([demo_h5], history=8, horizon=8, n_points=64)
    first, last = ds[0], ds[4]  # episode 0 has 5 actions
    assert not first["history_mask"].any() and (first["action_history"] == 0).all()
    np.testing.assert_array_equal(last["action_mask"].numpy(), [True] + [False] * 7)
    np.testing.assert_array_equal(last["actions"].numpy(), np.repeat(synth.action_value(0, [4], 13), 8, 0))
    np.testing.assert_array_equal(last["history_mask"].numpy(), [False] * 4 + [True] * 4)


def test_dataloader_workers_collate_to_valid_batches(demo_h5):
    ds = ManiSkillH5Dataset([demo_h5], n_points=128)
    ds[0]  # a handle opened in the parent must not leak into forked workers
    spec = BatchSpec(action_dim=13, horizon=8, history=8, proprio_dim=ds.proprio_dim, cameras=ds.cameras)
    serial = list(DataLoader(ds, batch_size=6, num_workers=0))
    parallel = list(DataLoader(ds, batch_size=6, num_workers=2))
    assert len(serial) == len(parallel) == 3
    for a, b in zip(serial, parallel):
        assert validate_batch(a, spec, train=True) == len(a["proprio"])
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)


def test_point_sampling_deterministic_per_seed_and_index(demo_h5):
    a = ManiSkillH5Dataset([demo_h5], n_points=64, seed=1)
    b = ManiSkillH5Dataset([demo_h5], n_points=64, seed=1)
    c = ManiSkillH5Dataset([demo_h5], n_points=64, seed=2)
    torch.testing.assert_close(a[7]["point_cloud"], b[7]["point_cloud"])
    torch.testing.assert_close(a[7]["point_cloud"], a[7]["point_cloud"])
    assert not torch.equal(a[7]["point_cloud"], c[7]["point_cloud"])


def test_gzip_block_cache_returns_the_stored_frames(make_h5):
    path = make_h5("gz.h5", lengths=(30,), compression="gzip")
    with h5py.File(path) as f:
        rgb, depth = f["traj_0/obs/sensor_data/fetch_head/rgb"], f["traj_0/obs/sensor_data/fetch_hand/depth"]
        assert rgb.chunks[0] > 1  # several frames per chunk, as RecordEpisode writes them
        rgb, depth = rgb[:], depth[:]
    for cache_mb in (0, 0.01, 64):  # off, evicting every few blocks, everything cached
        ds = ManiSkillH5Dataset([path], n_points=16, cache_mb=cache_mb)
        for t in (29, 0, 5, 17, 16, 3, 29):
            s = ds[t]
            np.testing.assert_array_equal(s["images"][0].numpy(), rgb[t].transpose(2, 0, 1))
            np.testing.assert_allclose(s["depth"][1].numpy(), depth[t, ..., 0] / 1000.0)
    assert 0 < ds._blocks.nbytes <= 64 * 2**20


def test_pickled_dataset_reads_the_same(demo_h5):
    ds = ManiSkillH5Dataset([demo_h5], n_points=32)
    before = ds[9]
    clone = pickle.loads(pickle.dumps(ds))  # what spawn-started workers get
    for k, v in clone[9].items():
        torch.testing.assert_close(v, before[k], rtol=0, atol=0, msg=k)


def test_privileged_keys_never_in_policy_obs(demo_h5):
    before = ManiSkillH5Dataset([demo_h5])[3]
    with h5py.File(demo_h5, "a") as f:
        for key in ("obj_pose_wrt_base", "goal_pos_wrt_base", "is_grasped"):
            f[f"traj_0/obs/extra/{key}"][...] = 1
    after = ManiSkillH5Dataset([demo_h5])[3]
    for k in before:
        torch.testing.assert_close(before[k], after[k], msg=k)


def test_stats_stream_and_round_trip(demo_h5, synth, tmp_path):
    ds = ManiSkillH5Dataset([demo_h5])
    st = ds.stats(progress=False)
    np.testing.assert_array_equal(st["action_low"], synth.action_value(0, 0, 13))
    np.testing.assert_array_equal(st["action_high"], synth.action_value(1, 11, 13))
    with h5py.File(demo_h5) as f:
        rows = [np.concatenate([f[f"traj_{k}/obs/agent/qpos"][:T], f[f"traj_{k}/obs/agent/qvel"][:T],
                                f[f"traj_{k}/obs/extra/tcp_pose_wrt_base"][:T]], 1)
                for k, T in ((0, 5), (1, 12))]
    rows = np.concatenate(rows).astype(np.float64)
    np.testing.assert_allclose(st["proprio_mean"], rows.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["proprio_std"], rows.std(0), rtol=1e-4, atol=1e-6)
    ds.save_stats(tmp_path / "stats.json", st)
    back = load_stats(tmp_path / "stats.json")
    for k in st:
        np.testing.assert_array_equal(back[k], st[k])


def test_folders_success_only_and_make_dataset(make_h5, tmp_path):
    make_h5("a.h5", lengths=(3, 4), successes=(False, True))
    make_h5("b.h5", lengths=(6,), sidecar=False)
    (tmp_path / ".tmp_c.h5").write_bytes(b"half written")  # incom collect's in-progress name: skipped
    assert len(ManiSkillH5Dataset([tmp_path])) == 3 + 4 + 6
    assert len(ManiSkillH5Dataset([tmp_path], success_only=True)) == 4 + 6  # b.h5: last h5 'success' value
    ds = make_dataset(tmp_path, PolicyConfig(history=2, horizon=3))
    assert isinstance(ds, ManiSkillH5Dataset) and ds[0]["actions"].shape == (3, 13)
    assert ds[0]["action_history"].shape == (2, 13) and ds[0]["point_cloud"].shape == (1024, 3)
    from incom.policies.incom import InComConfig, PointsConfig  # the count nests in InCoM's config
    ds = make_dataset(tmp_path, InComConfig(points=PointsConfig(n_points=300)))
    assert ds[0]["point_cloud"].shape == (300, 3)
    (tmp_path / "lr" / "meta").mkdir(parents=True)
    (tmp_path / "lr" / "meta" / "info.json").write_text("{}")
    with pytest.raises(ValueError, match="cannot mix"):
        make_dataset([tmp_path / "lr", tmp_path / "a.h5"], PolicyConfig())


def test_make_dataset_dispatches_lerobot_folders(tmp_path, monkeypatch):
    from incom.data import lerobot_v3

    calls = []
    monkeypatch.setattr(lerobot_v3, "LeRobotDataset", lambda root, **kw: calls.append((root, kw)) or kw)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text("{}")
    out = make_dataset(tmp_path, PolicyConfig(history=3, horizon=5, cameras=("cam_high",)))
    assert calls == [(tmp_path, out)]
    assert out == {"history": 3, "horizon": 5, "cameras": ("cam_high",), "n_points": 1024, "seed": 0,
                   "sampling": PointSampling()}


def test_truncated_and_garbage_files_name_the_file(make_h5, tmp_path):
    path = make_h5("trunc.h5", lengths=(4, 4))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="trunc.h5.*(corrupt|truncated)"):
        ds = ManiSkillH5Dataset([path])
        [ds[i] for i in range(len(ds))]
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not an hdf5 file" * 100)
    with pytest.raises(ValueError, match="junk.h5: cannot open as HDF5"):
        ManiSkillH5Dataset([junk])


def test_corrupt_image_chunk_is_caught_when_read(make_h5):
    path = make_h5("late.h5", lengths=(4,), compression="gzip")
    with h5py.File(path) as f:
        chunk = f["traj_0/obs/sensor_data/fetch_hand/rgb"].id.get_chunk_info(0)
    with open(path, "r+b") as fh:  # metadata intact, so this only shows when the images are decompressed
        fh.seek(chunk.byte_offset + 10)
        fh.write(b"\xff" * 64)
    ds = ManiSkillH5Dataset([path])
    with pytest.raises(ValueError, match=r"late.h5 traj_0 step 0: cannot read"):
        ds[0]


def edit(path, fn):
    with h5py.File(path, "a") as f:
        fn(f)
    return path


@pytest.mark.parametrize("change, message", [
    (lambda f: f.create_group("junk"), "no traj_<k> groups"),
    (lambda f: f.move("traj_1/obs/sensor_data/fetch_hand", "traj_1/obs/sensor_data/fetch_left"),
     r"traj_1: missing obs/sensor_data/fetch_hand/rgb \(cameras present: \['fetch_head', 'fetch_left'\]\)"),
    (lambda f: f.__delitem__("traj_0/obs"), "traj_0: missing group 'obs'"),
    (lambda f: (f.__delitem__("traj_1/actions"), f.create_dataset("traj_1/actions", data=np.zeros((2, 13)))),
     r"traj_1: obs/agent/qpos has 5 steps but there are 2 actions"),
    (lambda f: (f.__delitem__("traj_1/actions"), f.create_dataset("traj_1/actions", data=np.zeros((4, 7)))),
     r"traj_1: action_dim is 7, but earlier episodes have 13"),
    (lambda f: (f.__delitem__("traj_0/actions"), f.create_dataset("traj_0/actions", data=np.zeros((0, 13)))),
     r"traj_0: episode has 0 actions"),
])
def test_wrong_layout_names_file_and_episode(make_h5, change, message):
    path = make_h5("bad.h5", lengths=(4, 4), sidecar=False)
    if message.startswith("no traj"):
        path = make_h5("bad.h5", lengths=(), sidecar=False)
    edit(path, change)
    with pytest.raises(ValueError, match=r"bad.h5.*" + message):
        ManiSkillH5Dataset([path])


def test_short_episodes_and_sidecar_mismatch(make_h5):
    path = make_h5("short.h5", lengths=(5, 12))
    with pytest.raises(ValueError,
                       match=r"short.h5 traj_0: episode has 5 actions, shorter than min_episode_length=8"):
        ManiSkillH5Dataset([path], min_episode_length=8)
    edit(path, lambda f: (f.__delitem__("traj_1/actions"),
                          f.create_dataset("traj_1/actions", data=np.zeros((11, 13)))))
    with pytest.raises(ValueError,
                       match=r"short.h5 traj_1: 11 actions but the sidecar says elapsed_steps=12"):
        ManiSkillH5Dataset([path])


def test_bad_paths_and_sidecar_name_the_file(make_h5, tmp_path):
    with pytest.raises(ValueError, match="nowhere.h5: no such file or folder"):
        ManiSkillH5Dataset([tmp_path / "nowhere.h5"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty: folder contains no .h5 files"):
        ManiSkillH5Dataset([tmp_path / "empty"])
    path = make_h5("side.h5", lengths=(3,))
    path.with_suffix(".json").write_text("{not json")
    with pytest.raises(ValueError, match="side.json: not a ManiSkill trajectory sidecar"):
        ManiSkillH5Dataset([path])
    path.with_suffix(".json").write_text('{"episodes": [{"episode_id": 0}, {"episode_id": 7}]}')
    with pytest.raises(ValueError,
                       match=r"side.h5: sidecar lists episodes missing from the h5 file: \['traj_7'\]"):
        ManiSkillH5Dataset([path])


def test_open_file_cap_closes_old_handles(make_h5, tmp_path, monkeypatch):
    from incom.data import maniskill_h5

    for k in range(4):
        make_h5(f"ep{k}.h5", lengths=(3,), seed=k)
    ds = ManiSkillH5Dataset([tmp_path], n_points=16)
    first = [ds[i]["proprio"] for i in range(len(ds))]
    monkeypatch.setattr(maniskill_h5, "MAX_OPEN_FILES", 2)
    capped = ManiSkillH5Dataset([tmp_path], n_points=16)
    for _ in range(2):
        for i in range(len(capped)):
            torch.testing.assert_close(capped[i]["proprio"], first[i])
            assert len(capped._handles) <= 2


def test_sample_cache_serves_identical_samples_without_rereading(demo_h5, monkeypatch):
    cold = ManiSkillH5Dataset([demo_h5], n_points=32, sample_cache_mb=0)
    ds = ManiSkillH5Dataset([demo_h5], n_points=32)
    first = ds[9]
    first["extra"] = torch.zeros(1)  # a caller's own key must not leak into the cache
    monkeypatch.setattr(ds, "_load", lambda i: pytest.fail("a cached sample was loaded again"))
    again = ds[9]
    assert "extra" not in again
    for k, v in cold[9].items():
        torch.testing.assert_close(again[k], v, rtol=0, atol=0, msg=k)
    loads = []
    monkeypatch.setattr(cold, "_load", lambda i: loads.append(i) or {"step": torch.tensor(i)})
    cold[9], cold[9]
    assert loads == [9, 9]  # sample_cache_mb=0: off
