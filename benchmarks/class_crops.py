"""A contact sheet of labelled objects of each class, cut from a dataset's left images:
what the synthetic pedestrians and cyclists (or real KITTI's) look like to the detector.

    python benchmarks/class_crops.py --data data/kl2k --split val --out runs/class_crops.png \
        [--classes Car,Pedestrian,Cyclist] [--per-class 12] [--min-height 40]

Each row is one class: the first ``--per-class`` objects of the split whose 2D box is at
least ``--min-height`` pixels tall and not occluded, scaled to a common row height, with
their 3D size and depth underneath. Also prints the class counts and mean sizes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from tlnet.atomic import atomic_path
from tlnet.data.kitti import read_labels


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--out", required=True)
    ap.add_argument("--classes", default="Car,Pedestrian,Cyclist")
    ap.add_argument("--per-class", type=int, default=12)
    ap.add_argument("--min-height", type=float, default=40.0)
    ap.add_argument("--row-height", type=int, default=96)
    args = ap.parse_args()
    root = Path(args.data)
    ids = (root / "ImageSets" / f"{args.split}.txt").read_text().split()
    classes = args.classes.split(",")
    crops = {c: [] for c in classes}
    sizes = {c: [] for c in classes}
    for fid in ids:
        labels = read_labels(root / "training" / "label_2" / f"{fid}.txt")
        image = None
        for t, b2, b3, occ in zip(labels.types, labels.box2d, labels.boxes, labels.occluded):
            if t not in crops:
                continue
            sizes[t].append(b3[3:6])
            if len(crops[t]) >= args.per_class or b2[3] - b2[1] < args.min_height or occ > 0:
                continue
            if image is None:
                image = Image.open(root / "training" / "image_2" / f"{fid}.png").convert("RGB")
            pad = 0.1 * (b2[3] - b2[1])
            box = (max(0, b2[0] - pad), max(0, b2[1] - pad), min(image.width, b2[2] + pad),
                   min(image.height, b2[3] + pad))
            crop = image.crop(tuple(int(round(v)) for v in box))
            crop = crop.resize((max(1, round(crop.width * args.row_height / crop.height)), args.row_height))
            crops[t].append((crop, f"{b3[3]:.2f} {b3[4]:.2f} {b3[5]:.2f} m, z {b3[2]:.0f}"))
    label_h = 14
    width = max(sum(c.width + 4 for c, _ in row) for row in crops.values()) + 110
    sheet = Image.new("RGB", (width, len(classes) * (args.row_height + label_h + 8)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for r, cls in enumerate(classes):
        y = r * (args.row_height + label_h + 8)
        draw.text((4, y + args.row_height // 2), cls, fill=(0, 0, 0))
        x = 110
        for crop, text in crops[cls]:
            sheet.paste(crop, (x, y))
            draw.text((x, y + args.row_height + 1), text[: max(1, crop.width // 6)], fill=(60, 60, 60))
            x += crop.width + 4
    with atomic_path(args.out) as tmp:
        sheet.save(tmp, format="PNG")
    for cls in classes:
        s = np.array(sizes[cls]) if sizes[cls] else np.zeros((0, 3))
        mean = s.mean(axis=0) if len(s) else [float("nan")] * 3
        print(f"{cls}: {len(s)} objects in {len(ids)} frames; mean (h, w, l) {mean[0]:.2f} {mean[1]:.2f} {mean[2]:.2f} m")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
