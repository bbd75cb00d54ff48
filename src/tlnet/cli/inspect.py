"""``tlnet inspect``: read every frame of a split and summarise it (a dataset check)."""

from __future__ import annotations

from collections import Counter


def register(sub) -> None:
    p = sub.add_parser("inspect", help="read every frame of a KITTI-layout split and print a summary",
                       description="Reads images, calibration, labels and planes of every frame of a split "
                                   "through the same code path as training, so a broken file is found now.")
    p.add_argument("--data", required=True, help="dataset root (holding training/ and ImageSets/)")
    p.add_argument("--split", default="train", help="split name or split file (default: train)")
    p.add_argument("--stereo", action="store_true", help="also check right images and P3")
    p.set_defaults(func=run)


def run(args) -> int:
    from tqdm import tqdm

    from ..data.dataset import KittiDataset
    from ..geometry import stereo_baseline

    ds = KittiDataset(args.data, args.split, stereo=args.stereo)
    types = Counter()
    sizes = Counter()
    baselines = []
    for frame in tqdm(ds, total=len(ds), desc="inspect", unit="frame"):
        types.update(frame.labels.types)
        sizes[frame.image_size] += 1
        if frame.P3 is not None:
            baselines.append(stereo_baseline(frame.P2, frame.P3))
    print(f"split {ds.split_file}: {len(ds)} frames, plane: "
          f"{'default (no planes/ folder)' if ds.use_default_plane else 'planes/'}")
    print("image sizes: " + ", ".join(f"{w}x{h} ({n})" for (w, h), n in sizes.most_common()))
    print("objects: " + (", ".join(f"{t} {n}" for t, n in types.most_common()) or "none"))
    if baselines:
        print(f"stereo baseline: {min(baselines):.3f} .. {max(baselines):.3f} m")
    return 0
