"""``tlnet viz``: pictures of detections and of TLNet's coherence scores."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("viz", help="draw detections (image + bird's-eye view) or the coherence figure")
    vs = p.add_subparsers(dest="viz_command", metavar="WHAT", required=True)
    b = vs.add_parser("boxes", help="ground truth and predictions on the left/right images and in BEV")
    b.add_argument("--data", required=True, help="dataset root")
    b.add_argument("--frame", required=True, help="frame id, e.g. 000042")
    b.add_argument("--results", help="folder of KITTI result files (tlnet infer output); or use --checkpoint")
    b.add_argument("--checkpoint", help="run this checkpoint on the frame instead of reading --results")
    b.add_argument("--min-score", type=float, default=0.3, help="draw predictions scoring at least this (default 0.3)")
    b.add_argument("--out", required=True, help="output PNG")
    b.set_defaults(func=run_boxes)
    c = vs.add_parser("coherence", help="left/right RoI activations of a few channels with their scores s_i")
    c.add_argument("--checkpoint", required=True, help="a stereo checkpoint")
    c.add_argument("--data", required=True)
    c.add_argument("--frame", required=True)
    c.add_argument("--out", required=True, help="output PNG")
    c.add_argument("--channels", type=int, default=6)
    c.set_defaults(func=run_coherence)


def _frame(data, frame_id, stereo):
    from pathlib import Path

    from ..data.dataset import KittiDataset
    from ..errors import TLNetError

    root = Path(data)
    if not (root / "training" / "image_2" / f"{frame_id}.png").is_file():
        raise TLNetError(f"no frame {frame_id} (training/image_2/{frame_id}.png missing)", root)
    has_labels = (root / "training" / "label_2" / f"{frame_id}.txt").is_file()
    return KittiDataset(root, [frame_id], stereo=stereo, with_labels=has_labels)[0]


def run_boxes(args) -> int:
    from pathlib import Path

    from ..data.kitti import read_labels
    from ..errors import TLNetError
    from ..viz import save_detection_figure

    pred = scores = None
    stereo = (Path(args.data) / "training" / "image_3" / f"{args.frame}.png").is_file()
    frame = _frame(args.data, args.frame, stereo)
    if args.checkpoint:
        from ..inference import load_model, predict_frame

        model, _ = load_model(args.checkpoint)
        if model.stereo and not stereo:
            raise TLNetError(f"stereo checkpoint but no right image for frame {args.frame}", args.data)
        objects = predict_frame(model, frame)
        pred, scores = objects.boxes, objects.score
    elif args.results:
        objects = read_labels(Path(args.results) / f"{args.frame}.txt", require_score=True)
        pred, scores = objects.boxes, objects.score
    if pred is not None:
        keep = scores >= args.min_score
        pred, scores = pred[keep], scores[keep]
    gt = frame.labels.of_type("Car", "Van", "Pedestrian", "Cyclist").boxes
    path = save_detection_figure(args.out, frame.left, frame.P2, frame.right, frame.P3, gt, pred, scores,
                                 title=f"frame {args.frame}")
    print(f"wrote {path}")
    return 0


def run_coherence(args) -> int:
    from ..errors import TLNetError
    from ..inference import load_model
    from ..model.detector import make_input
    from ..viz import save_coherence_figure

    model, cfg = load_model(args.checkpoint)
    if not model.stereo:
        raise TLNetError("the coherence figure needs a stereo checkpoint (this one is mono)", args.checkpoint)
    frame = _frame(args.data, args.frame, True)
    try:
        res = save_coherence_figure(args.out, model, make_input(frame, cfg.model), args.channels)
    except ValueError as exc:
        raise TLNetError(str(exc), args.checkpoint) from None
    s = res["scores"]
    print(f"wrote {args.out}: {len(s)} channels, s_i from {s.min():.2f} to {s.max():.2f} (mean {s.mean():.2f})")
    return 0
