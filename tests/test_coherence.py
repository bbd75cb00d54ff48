"""Coherence reweighting (TLNet's fusion) and the stereo geometry it relies on."""

import numpy as np
import torch

from tlnet.geometry import project_box3d_to_2d
from tlnet.model.coherence import coherence_scores, fuse

from conftest import F, P2_KITTI, P3_KITTI


def test_identical_features_score_one():
    x = torch.rand(3, 5, 4, 4) + 0.1
    s = coherence_scores(x, x.clone())
    torch.testing.assert_close(s, torch.ones(3, 5))


def test_orthogonal_channels_score_zero():
    a = torch.zeros(1, 1, 2, 2)
    b = torch.zeros(1, 1, 2, 2)
    a[0, 0, 0, 0] = 1.0  # disjoint supports: dot product 0
    b[0, 0, 1, 1] = 2.0
    assert coherence_scores(a, b)[0, 0] == 0.0


def test_hand_computed_cosine_and_scale_invariance():
    a = torch.tensor([1.0, 2.0, 0.0, 2.0]).view(1, 1, 2, 2)
    b = torch.tensor([2.0, 0.0, 1.0, 2.0]).view(1, 1, 2, 2)
    # <a,b> = 2 + 0 + 0 + 4 = 6, |a| = 3, |b| = 3 -> 2/3
    assert torch.isclose(coherence_scores(a, b)[0, 0], torch.tensor(2 / 3))
    x, y = torch.rand(2, 6, 3, 3), torch.rand(2, 6, 3, 3)
    scale = torch.tensor([1.0, 3.0, 0.5, 7.0, 1.0, 2.0]).view(1, 6, 1, 1)
    torch.testing.assert_close(coherence_scores(x * scale, y), coherence_scores(x, y))


def test_zero_channel_scores_zero_and_is_finite():
    x = torch.rand(1, 3, 2, 2)
    y = x.clone()
    y[0, 1] = 0.0
    s = coherence_scores(x, y)
    assert s[0, 1] == 0.0 and torch.isfinite(s).all()
    fused = fuse(x, y, "reweight")
    assert torch.all(fused[0, 1] == 0)


def test_official_variant_is_clamped_correlation():
    a = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 1, 2, 2)
    assert torch.isclose(coherence_scores(a, a + 5, "official")[0, 0], torch.tensor(1.0))
    assert coherence_scores(a, -a, "official")[0, 0] == 0.0  # correlation -1 clamped
    assert torch.isclose(coherence_scores(a, -a)[0, 0], torch.tensor(-1.0))  # paper cosine keeps the sign


def test_official_maps_are_mean_centred_and_unit_norm_in_the_rpn():
    """Hand case: the maps [1 2; 3 4] (mean 2.5) and [1 2; 3 4] + 5 correlate perfectly
    (s = 1); official refinement maps are the mean-centred [-1.5 -0.5; 0.5 1.5] of both
    views, official RPN maps the same scaled to unit norm (norm sqrt 5)."""
    a = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 1, 2, 2)
    centred = torch.tensor([-1.5, -0.5, 0.5, 1.5]).view(1, 1, 2, 2)
    off = dict(variant="official", maps="official")
    torch.testing.assert_close(fuse(a, a + 5, "reweight", **off), 2 * centred)
    torch.testing.assert_close(fuse(a, a + 5, "reweight", **off, rpn=True), 2 * centred / 5 ** 0.5)
    # anti-correlated views score 0: the channel is switched off
    assert torch.count_nonzero(fuse(a, -a, "reweight", **off)) == 0
    # raw maps (paper) are kept by default, whatever the score; addition ignores both
    torch.testing.assert_close(fuse(a, a + 5, "reweight", "official", rpn=True), 2 * a + 5)
    torch.testing.assert_close(fuse(a, a + 5, "add", **off), 2 * a + 5)
    # on fine crops the RPN normalises before pooling (the official crop -> normalise -> resize)
    x, y = torch.rand(3, 2, 8, 8), torch.rand(3, 2, 8, 8)
    s = coherence_scores(x, y, "official")[:, :, None, None]

    def unit(t):
        t = t - t.mean(dim=(2, 3), keepdim=True)
        return t / (t.flatten(2).norm(dim=2)[:, :, None, None] + 1e-7)

    want = s * torch.nn.functional.avg_pool2d(unit(x) + unit(y), 4)
    torch.testing.assert_close(fuse(x, y, "reweight", **off, pool=4, rpn=True), want)
    # (normalising after pooling would differ: the pooled maps do not have unit norm)
    assert not torch.allclose(want, s * (unit(torch.nn.functional.avg_pool2d(x, 4))
                                         + unit(torch.nn.functional.avg_pool2d(y, 4))), atol=1e-3)


def test_fusions_are_symmetric_and_shaped():
    x, y = torch.rand(4, 3, 5, 5), torch.rand(4, 3, 5, 5)
    for method in ("reweight", "add"):
        torch.testing.assert_close(fuse(x, y, method), fuse(y, x, method))
    s = coherence_scores(x, y)[:, :, None, None]
    torch.testing.assert_close(fuse(x, y, "reweight"), s * x + s * y)
    assert fuse(x, y, "concat").shape == (4, 6, 5, 5)


def test_gradients_reach_both_views():
    x = torch.rand(2, 3, 4, 4, requires_grad=True)
    y = torch.rand(2, 3, 4, 4, requires_grad=True)
    fuse(x, y, "reweight").sum().backward()
    assert x.grad.abs().sum() > 0 and y.grad.abs().sum() > 0


def test_right_roi_is_left_roi_shifted_by_disparity():
    # a box facing the camera (ry = 0), fully visible: its RoIs differ by f*b/z horizontally
    box = np.array([[1.0, 1.6, 20.0, 1.5, 1.6, 3.9, 0.0]])
    left, _ = project_box3d_to_2d(box, P2_KITTI)
    right, _ = project_box3d_to_2d(box, P3_KITTI)
    b = (P2_KITTI[0, 3] - P3_KITTI[0, 3]) / F
    # the box edges that bound the projection lie at depths z - w/2 (near face), so
    # each vertical edge shifts by f*b/z_edge; check the edge depths explicitly
    near = 20.0 - 0.8
    np.testing.assert_allclose(left[0, [0, 2]] - right[0, [0, 2]], F * b / near, rtol=1e-3)
    np.testing.assert_allclose(left[0, [1, 3]], right[0, [1, 3]], atol=0.6)  # rectified: same rows (up to P[1,3] offsets)


def test_pooled_fusion_measures_coherence_on_the_fine_grid():
    """A one-pixel shift between the views is invisible after 2x2 pooling but not on the
    fine grid: with pool=2 the score is measured before pooling."""
    fine_l = torch.zeros(1, 1, 4, 4)
    fine_l[0, 0, ::2, ::2] = 1.0
    fine_r = torch.zeros(1, 1, 4, 4)
    fine_r[0, 0, 1::2, 1::2] = 1.0  # same 2x2 averages, disjoint pixels
    pooled_l = torch.nn.functional.avg_pool2d(fine_l, 2)
    pooled_r = torch.nn.functional.avg_pool2d(fine_r, 2)
    assert coherence_scores(pooled_l, pooled_r)[0, 0] == 1.0
    assert coherence_scores(fine_l, fine_r)[0, 0] == 0.0
    assert fuse(fine_l, fine_r, "reweight", pool=2).abs().sum() == 0  # s = 0 silences the channel
    torch.testing.assert_close(fuse(fine_l, fine_l, "reweight", pool=2), 2 * pooled_l)  # s = 1
    torch.testing.assert_close(fuse(fine_l, fine_r, "add", pool=2), pooled_l + pooled_r)
    assert fuse(fine_l, fine_r, "concat", pool=2).shape == (1, 2, 2, 2)
