"""The fast paths of a training step give what the plain ones give."""

import numpy as np
import pytest
import torch

from tlnet.config import make_config
from tlnet.data.dataset import KittiDataset
from tlnet.errors import TLNetError
from tlnet.geometry import project_box3d_to_2d, project_box3d_to_2d_torch
from tlnet.model.detector import TLNet, make_input
from tlnet.training import FrameCache, frame_stream

from conftest import P2_KITTI, P3_KITTI
from test_model import scene  # noqa: F401  (module fixture: a 2-frame stereo scene)


def test_torch_projection_equals_numpy_including_near_and_behind_boxes():
    rng = np.random.default_rng(0)
    n = 400
    boxes = np.stack([rng.uniform(-20, 20, n), rng.uniform(0.5, 2.5, n), rng.uniform(-3, 60, n),
                      rng.uniform(1.2, 2.0, n), rng.uniform(1.4, 2.0, n), rng.uniform(3, 5, n),
                      rng.uniform(-np.pi, np.pi, n)], axis=1)
    boxes[:3, 2] = [0.5, -5.0, 1.0]  # crossing the near plane, entirely behind, crossing
    ref = np.stack([project_box3d_to_2d(boxes, P, (1242, 375))[0] for P in (P2_KITTI, P3_KITTI)])
    out = project_box3d_to_2d_torch(torch.from_numpy(boxes), [P2_KITTI, P3_KITTI], (1242, 375)).numpy()
    assert np.isnan(ref[:, 1]).all() and np.isnan(out[:, 1]).all()  # behind the camera: no box
    assert np.isfinite(ref[:, [0, 2]]).all()
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9, equal_nan=True)
    single = project_box3d_to_2d_torch(torch.from_numpy(boxes), P2_KITTI, (1242, 375)).numpy()
    np.testing.assert_allclose(single, ref[0], rtol=0, atol=1e-9, equal_nan=True)


def test_anchor_pool_is_computed_once_per_camera_and_plane(scene):  # noqa: F811
    cfg = make_config("tiny", mode="stereo").model
    model = TLNet(cfg)
    inp = make_input(KittiDataset(scene, "train", stereo=True)[0], cfg)
    first = model.anchor_pool(inp)
    assert model.anchor_pool(inp) is first  # the same frame geometry: no recomputation
    flipped = model.anchor_pool(inp.flip())  # another camera and plane: another pool
    assert flipped is not first and len(model._pools) == 2
    prob = np.ones((cfg.image_height // 32, cfg.image_width // 32))
    anchors = model.select_anchors(prob, inp)
    rois = model.project_rois(anchors, inp)
    assert rois.shape == (2, len(anchors), 5) and rois.dtype == torch.float32
    assert torch.equal(rois[:, :, 0], torch.tensor([[0.0], [1.0]]).expand(2, len(anchors)))
    sx = cfg.image_width / inp.image_size[0]
    ref = (project_box3d_to_2d(anchors, inp.P3, inp.image_size)[0][:, 0] + 0.5) * sx  # pixel centres kept
    np.testing.assert_allclose(rois[1, :, 1].numpy(), ref, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("keep", [True, False])
def test_frame_stream_with_a_worker_yields_the_in_process_frames(scene, keep):  # noqa: F811
    cfg = make_config("tiny", mode="stereo").model
    ds = KittiDataset(scene, "train", stereo=True)
    jobs = [(it, idx) for it, idx in enumerate([1, 0, 0, 1, 1, 0])]
    plain = FrameCache(ds, cfg, max_pixels=None if keep else 0)
    fast = FrameCache(ds, cfg, max_pixels=None if keep else 0)
    a = list(frame_stream(plain, jobs, workers=0))
    b = list(frame_stream(fast, jobs, workers=1))
    assert [it for it, _ in b] == list(range(6))
    for (_, x), (_, y) in zip(a, b):
        assert x.frame_id == y.frame_id
        assert torch.equal(x.images, y.images) and np.array_equal(x.P3, y.P3)
    assert len(fast.items) == (2 if keep else 0)
    # the cache holds ordinary tensors, not the worker's shared-memory ones (one fd each)
    assert not any(inp.images.is_shared() for _, inp in b)


def test_frame_stream_worker_error_is_the_one_line_error(scene, tmp_path):  # noqa: F811
    import shutil

    root = tmp_path / "broken"
    shutil.copytree(scene, root)
    (root / "training" / "image_3" / "000001.png").write_bytes(b"not a png")
    cfg = make_config("tiny", mode="stereo").model
    cache = FrameCache(KittiDataset(root, "train", stereo=True), cfg)
    with pytest.raises(TLNetError) as err:
        list(frame_stream(cache, [(0, 0), (1, 1)], workers=1))
    assert "\n" not in str(err.value) and "000001.png" in str(err.value)


def test_training_with_a_worker_equals_training_without(scene, tmp_path):  # noqa: F811
    """Same steps whatever train.workers: the loader must not touch the torch RNG (dropout),
    and a run resumed with a worker continues exactly."""
    from tlnet.training import load_checkpoint_file, train

    sets = ["train.stage_iters=2,2,2,2", "train.checkpoint_every=100", "model.dropout=0.5"]
    train(make_config("tiny", sets + ["train.workers=0"], mode="stereo"), scene, "train", tmp_path / "w0",
          progress=False)
    train(make_config("tiny", sets + ["train.workers=1"], mode="stereo"), scene, "train", tmp_path / "w1",
          progress=False, max_iterations=5)
    train(make_config("tiny", sets + ["train.workers=1"], mode="stereo"), scene, "train", tmp_path / "w1",
          resume=True, progress=False)
    a = load_checkpoint_file(tmp_path / "w0" / "final.pt")
    b = load_checkpoint_file(tmp_path / "w1" / "final.pt")
    assert b["config"]["train"]["workers"] == 1
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
