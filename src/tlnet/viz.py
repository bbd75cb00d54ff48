"""Pictures: 3D boxes drawn on the stereo images, a bird's-eye view, the coherence figure.

All functions write PNG files with matplotlib's Agg backend (no display needed).
Ground truth is drawn in green, predictions in orange (the paper's colours).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path
from .geometry import bev_corners, box3d_corners, project_points
from .geometry.camera import BOX_EDGES, NEAR_Z

GT_COLOUR = "#2ca02c"
PRED_COLOUR = "#ff7f0e"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def box_edges_2d(boxes: np.ndarray, P: np.ndarray) -> list:
    """Projected edge segments of 3D boxes: a list of ((u0, v0), (u1, v1)), near-plane clipped."""
    segs = []
    for corners in box3d_corners(boxes):
        for a, b in BOX_EDGES:
            p, q = corners[a].copy(), corners[b].copy()
            if p[2] < NEAR_Z and q[2] < NEAR_Z:
                continue
            if p[2] < NEAR_Z or q[2] < NEAR_Z:  # cut the edge where it crosses the near plane
                t = (NEAR_Z - p[2]) / (q[2] - p[2])
                cut = p + t * (q - p)
                p, q = (cut, q) if p[2] < NEAR_Z else (p, cut)
            uv = project_points(np.stack([p, q]), P)
            segs.append((tuple(uv[0]), tuple(uv[1])))
    return segs


def draw_boxes(ax, image: np.ndarray, P: np.ndarray, gt=None, pred=None, scores=None, title: str = "") -> None:
    """Show ``image`` on ``ax`` with ground-truth and predicted 3D boxes projected by P."""
    ax.imshow(image)
    for boxes, colour in ((gt, GT_COLOUR), (pred, PRED_COLOUR)):
        if boxes is None or len(boxes) == 0:
            continue
        for (u0, v0), (u1, v1) in box_edges_2d(np.asarray(boxes), P):
            ax.plot([u0, u1], [v0, v1], color=colour, linewidth=1.0)
    if pred is not None and scores is not None:
        for box, s in zip(np.asarray(pred), scores):
            uv = project_points(box[None, :3] - [[0, box[3], 0]], P)[0]
            # a label outside the image would stretch the figure layout around it
            if np.isfinite(uv).all() and 0 <= uv[0] < image.shape[1] and 0 <= uv[1] < image.shape[0]:
                ax.text(uv[0], uv[1] - 2, f"{s:.2f}", color=PRED_COLOUR, fontsize=6, clip_on=True)
    ax.set_xlim(0, image.shape[1])
    ax.set_ylim(image.shape[0], 0)
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize=8)


def draw_bev(ax, P2: np.ndarray, image_width: int, gt=None, pred=None, max_depth: float = 70.0) -> None:
    """Bird's-eye view (x right, z up the page) with box footprints and the camera frustum."""
    f, cx = P2[0, 0], P2[0, 2]
    half = max(abs(0 - cx), abs(image_width - cx)) / f * max_depth
    for u in (0, image_width):
        ax.plot([0, (u - cx) / f * max_depth], [0, max_depth], color="0.6", linewidth=0.8, linestyle="--")
    for boxes, colour in ((gt, GT_COLOUR), (pred, PRED_COLOUR)):
        if boxes is None or len(boxes) == 0:
            continue
        for fp in bev_corners(np.asarray(boxes)):
            loop = np.vstack([fp, fp[:1]])
            ax.plot(loop[:, 0], loop[:, 1], color=colour, linewidth=1.0)
            front = fp[:2].mean(axis=0)  # corners 0, 1 are the front face
            ax.plot([fp.mean(axis=0)[0], front[0]], [fp.mean(axis=0)[1], front[1]], color=colour, linewidth=1.0)
    ax.set_xlim(-min(half, 40), min(half, 40))
    ax.set_ylim(0, max_depth)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(True, linewidth=0.3)


def save_detection_figure(path, left, P2, right=None, P3=None, gt=None, pred=None, scores=None, title="") -> Path:
    """Left (and right) image with boxes, plus the bird's-eye view, as one PNG."""
    plt = _plt()
    rows = 2 if right is not None else 1
    fig = plt.figure(figsize=(14, 3.2 * rows + 0.5))
    grid = fig.add_gridspec(rows, 2, width_ratios=[4, 1])
    draw_boxes(fig.add_subplot(grid[0, 0]), left, P2, gt, pred, scores, title=f"{title} left".strip())
    if right is not None:
        draw_boxes(fig.add_subplot(grid[1, 0]), right, P3, gt, pred, None, title="right")
    draw_bev(fig.add_subplot(grid[:, 1]), P2, left.shape[1], gt, pred)
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_path(path) as tmp:  # creates the folder
            fig.savefig(tmp, format="png", dpi=110)
    finally:
        plt.close(fig)
    return path


def save_coherence_figure(path, model, inp, channels: int = 6) -> dict:
    """The paper's channel figure for the best proposal of a stereo frame.

    Crops the refinement RoI of the highest-scoring detection (or proposal) from the
    left and right feature maps, and shows a few channels (top row left, bottom row
    right) with their coherence score s_i: the highest, the lowest and some between.
    Returns the scores of all channels and the box used.
    """
    import torch
    from .model.coherence import coherence_scores

    if not model.stereo:
        raise ValueError("the coherence figure needs a stereo model")
    out = model.predict(inp)
    box = out["boxes"][:1] if len(out["boxes"]) else out["proposals"][:1]
    if len(box) == 0:
        raise ValueError("no proposal on this frame")
    with torch.no_grad():
        _, feat, _ = model.features(inp)
        # the crops (on the grid) on which the model measures s_i for refinement: the figure
        # shows the scores the model uses
        left, right = model.roi_crops(feat, box, inp, "refine")
        s = coherence_scores(left, right, model.cfg.coherence)[0].cpu().numpy()
    order = np.argsort(-s)
    active = [c for c in order if left[0, c].abs().sum() > 0]
    pick = np.unique(np.array(active)[np.linspace(0, len(active) - 1, min(channels, len(active))).astype(int)])
    pick = pick[np.argsort(-s[pick])]
    plt = _plt()
    fig, axes = plt.subplots(2, len(pick), figsize=(1.8 * len(pick), 4), squeeze=False)
    for k, c in enumerate(pick):
        for row, crop in enumerate((left, right)):
            ax = axes[row, k]
            ax.imshow(crop[0, c].cpu().numpy(), cmap="viridis")
            ax.set_xticks([])
            ax.set_yticks([])
        axes[0, k].set_title(f"ch {c}: s={s[c]:.2f}", fontsize=8)
    axes[0, 0].set_ylabel("left", fontsize=8)
    axes[1, 0].set_ylabel("right", fontsize=8)
    fig.suptitle(f"frame {inp.frame_id}: RoI of box at z={box[0, 2]:.1f} m", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_path(path) as tmp:  # creates the folder
            fig.savefig(tmp, format="png", dpi=120)
    finally:
        plt.close(fig)
    return {"scores": s, "box": box[0], "channels": pick}


def detection_frame(left: np.ndarray, P2: np.ndarray, boxes: np.ndarray, scores=None, title: str = "",
                    bev_depth: float = 60.0, gt=None) -> np.ndarray:
    """One video frame (H, W + H, 3) uint8: the left image with the predicted 3D boxes
    (and the ground truth ``gt``, green) projected by P2, and beside it a square bird's-eye
    view (x across, z up; 10 m grid, the camera's field of view dashed). Drawn with Pillow: a frame of a sequence costs a few
    milliseconds, where :func:`save_detection_figure`'s matplotlib takes a large part of a
    second. Height and width are even (H.264 needs them)."""
    from PIL import Image, ImageDraw

    h, w = left.shape[:2]
    side = h - h % 2
    canvas = Image.new("RGB", (w + side + (w + side) % 2, side), (255, 255, 255))
    canvas.paste(Image.fromarray(np.ascontiguousarray(left[:side])), (0, 0))
    draw = ImageDraw.Draw(canvas)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    gt = np.zeros((0, 7)) if gt is None else np.asarray(gt, dtype=np.float64).reshape(-1, 7)
    for group, colour in ((gt, GT_COLOUR), (boxes, PRED_COLOUR)):
        for (u0, v0), (u1, v1) in box_edges_2d(group, P2):
            if np.isfinite([u0, v0, u1, v1]).all() and max(abs(u0), abs(u1), abs(v0), abs(v1)) < 1e5:
                draw.line([(u0, v0), (u1, v1)], fill=colour, width=2)
    if scores is not None:
        for box, s in zip(boxes, scores):
            uv = project_points(box[None, :3] - [[0, box[3], 0]], P2)[0]
            if np.isfinite(uv).all() and 0 <= uv[0] < w and 0 <= uv[1] < side:
                draw.text((uv[0], uv[1] - 12), f"{s:.2f}", fill=PRED_COLOUR)
    if title:
        draw.text((6, 4), title, fill=(255, 255, 255))
    # bird's-eye view on its own canvas (lines leaving it are clipped, not drawn over the image):
    # the camera at the bottom centre, bev_depth metres to the top
    bev = Image.new("RGB", (canvas.width - w, side), (255, 255, 255))
    draw = ImageDraw.Draw(bev)
    scale = side / bev_depth
    ox, oy = side / 2, side - 1

    def to_px(x, z):
        return ox + x * scale, oy - z * scale

    for z in np.arange(10.0, bev_depth, 10.0):
        draw.line([to_px(-bev_depth / 2, z), to_px(bev_depth / 2, z)], fill=(225, 225, 225))
    f, cx = P2[0, 0], P2[0, 2]
    for u in (0, w):
        x_end = (u - cx) / f * bev_depth
        for t in np.arange(0.0, 1.0, 0.04):  # dashes
            draw.line([to_px(x_end * t, bev_depth * t), to_px(x_end * (t + 0.02), bev_depth * (t + 0.02))],
                      fill=(150, 150, 150))
    for group, colour in ((gt, GT_COLOUR), (boxes, PRED_COLOUR)):
        for fp in bev_corners(group):
            loop = [to_px(x, z) for x, z in np.vstack([fp, fp[:1]])]
            draw.line(loop, fill=colour, width=2)
            front = fp[:2].mean(axis=0)
            draw.line([to_px(*fp.mean(axis=0)), to_px(*front)], fill=colour, width=2)
    draw.line([(0, 0), (0, side)], fill=(0, 0, 0))
    canvas.paste(bev, (w, 0))
    return np.asarray(canvas)
