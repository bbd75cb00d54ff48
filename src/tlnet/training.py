"""Staged training (paper): objectness -> + RPN -> + refinement (Adam) -> SGD fine-tuning.

A run folder holds::

    RUN/config.json       the resolved configuration (also inside every checkpoint)
    RUN/last.pt           latest checkpoint (atomic: written to a temporary file, renamed)
    RUN/final.pt          checkpoint after the last iteration
    RUN/metrics.csv       losses per logged iteration
    RUN/val.csv           validation AP (when a validation split is given)

Determinism: frame order comes from (seed, epoch), mini-batch sampling from
(seed, iteration), and the torch RNG state (dropout) is saved in each checkpoint, so
``--resume`` continues with exactly the step an uninterrupted run would take next.
"""

from __future__ import annotations

import csv
import os
import time
from pathlib import Path

import numpy as np
import torch

from .config import Config, apply_override, config_from_dict, validate
from .data.dataset import KittiDataset
from .errors import TLNetError
from .model import precision as amp
from .model.detector import TLNet, make_input

STAGE_NAMES = ("objectness", "rpn", "refinement", "sgd")
MAX_SKIPPED_IN_A_ROW = 50  # fp16: consecutive overflowing steps after which the loss is reported


def stage_of(iteration: int, stage_iters) -> int:
    """1-based stage of a 0-based iteration under the schedule ``stage_iters``."""
    edges = np.cumsum(stage_iters)
    for k, edge in enumerate(edges):
        if iteration < edge:
            return k + 1
    return len(stage_iters)


def class_mean_size(ds: KittiDataset, cls: str) -> tuple:
    """Mean (h, w, l) of objects of class ``cls`` over the labels of a split."""
    sizes = [ds.labels(fid).of_type(cls).boxes[:, 3:6] for fid in ds.ids]
    sizes = np.concatenate(sizes) if sizes else np.zeros((0, 3))
    if len(sizes) == 0:
        raise TLNetError(f"no '{cls}' objects in the training split; cannot compute the anchor size", ds.split_file)
    return tuple(float(v) for v in sizes.mean(axis=0))


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def make_optimizer(model, cfg: Config, stage: int):
    t = cfg.train
    if stage >= 4:
        return torch.optim.SGD(model.parameters(), lr=t.sgd_lr, momentum=t.sgd_momentum, weight_decay=t.weight_decay,
                               foreach=True)
    return torch.optim.Adam(model.parameters(), lr=t.lr, weight_decay=t.weight_decay, foreach=True)


def save_checkpoint(path: Path, model, optimizer, cfg: Config, iteration: int, extra=None, scaler=None) -> None:
    """Write a checkpoint atomically (temporary file + rename). Weights are float32 whatever
    ``train.precision`` (autocast never changes the stored parameters)."""
    state = {
        "format": "tlnet-checkpoint-1",
        "mode": cfg.model.mode,
        "config": cfg.to_dict(),
        "iteration": iteration,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "optimizer_kind": type(optimizer).__name__,
        "torch_rng": torch.get_rng_state(),
        "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "extra": extra or {},
        "grad_scaler": scaler.state_dict() if scaler is not None else None,
    }
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint_file(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise TLNetError("checkpoint not found", path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for corrupt files
        raise TLNetError(f"not a readable checkpoint ({type(exc).__name__})", path) from None
    if not isinstance(state, dict) or state.get("format") != "tlnet-checkpoint-1":
        raise TLNetError("not a tlnet checkpoint", path)
    return state


class FrameCache:
    """Preprocessed network inputs per frame, kept in memory when they are small."""

    def __init__(self, ds: KittiDataset, cfg, max_pixels=256 * 832):
        self.ds, self.cfg = ds, cfg
        self.keep = max_pixels is None or cfg.image_height * cfg.image_width <= max_pixels
        self.items = {}

    def __getitem__(self, index):
        if index in self.items:
            return self.items[index]
        return self.put(index, make_input(self.ds[index], self.cfg))

    def put(self, index, inp):
        if self.keep:
            self.items[index] = inp
        return inp


class _Decode(torch.utils.data.Dataset):
    """DataLoader side of :func:`frame_stream`: a job (iteration, frame index, load) gives
    (iteration, frame index, FrameInput or None or the TLNetError it raised)."""

    def __init__(self, ds: KittiDataset, cfg):
        self.ds, self.cfg = ds, cfg

    def __len__(self):  # jobs come from the sampler; the length is never used for indexing
        return len(self.ds)

    def __getitem__(self, job):
        it, index, load = job
        if not load:
            return it, index, None
        try:
            return it, index, make_input(self.ds[index], self.cfg)
        except TLNetError as exc:  # re-raised in the training process as the one-line error it is
            return it, index, exc


def _first(batch):
    return batch


def frame_stream(cache: FrameCache, jobs: list, workers: int):
    """Yield (iteration, FrameInput) for ``jobs`` = [(iteration, frame index), ...] in order.

    With ``workers`` > 0, PNG decoding and resizing run in DataLoader processes a few
    frames ahead of the step; a frame the cache already holds (or will hold by the time
    its turn comes) is not decoded again. Order and content are those of ``workers=0``.
    """
    if workers == 0 or not jobs:
        for it, index in jobs:
            yield it, cache[index]
        return
    seen = set(cache.items)
    plan = []
    for it, index in jobs:
        plan.append((it, index, not (cache.keep and index in seen)))
        seen.add(index)
    # its own generator: a DataLoader otherwise draws its worker seed from the global torch RNG,
    # which would shift the dropout masks (and break exact resume, which restores that RNG)
    loader = torch.utils.data.DataLoader(_Decode(cache.ds, cache.cfg), batch_size=None, sampler=plan,
                                         num_workers=workers, prefetch_factor=4, collate_fn=_first,
                                         generator=torch.Generator().manual_seed(0))
    for it, index, inp in loader:
        if isinstance(inp, TLNetError):
            raise inp
        if inp is not None:
            # a worker's tensor lives in shared memory and holds a file descriptor; a cache of
            # thousands of them would exhaust both, so it keeps an ordinary copy
            inp.images = inp.images.clone()
        yield it, (cache.items[index] if inp is None else cache.put(index, inp))


def _log_row(path: Path, row: dict) -> None:
    new = not path.exists()
    fields = list(row)
    if not new:  # a run resumed by an older version keeps its file's columns
        with open(path, newline="") as fh:
            fields = next(csv.reader(fh), None) or fields
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)


def train(cfg: Config, data_root, split: str, out_dir, resume: bool = False, val_split: str | None = None,
          progress: bool = True, max_iterations: int | None = None, resume_overrides=()) -> dict:
    """Train a detector; returns a summary dict (iterations, seconds, last losses, val AP).

    ``max_iterations`` stops early (tests, benchmarks); the schedule itself is unchanged.
    On ``resume`` the configuration saved in the checkpoint is used; ``resume_overrides``
    (``train.key=value`` strings, e.g. a longer ``train.stage_iters``) are applied to it,
    while ``model.*`` overrides are refused because the saved weights fix the model.
    """
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.pt"
    if last.exists() and not resume:
        raise TLNetError("run folder already holds a checkpoint; pass --resume to continue it or choose another --out",
                         out)
    if resume and not last.exists():
        raise TLNetError("nothing to resume: no last.pt in the run folder", out)
    state = None
    if resume:
        state = load_checkpoint_file(last)
        saved = config_from_dict(state["config"])
        if saved.model.mode != cfg.model.mode:
            raise TLNetError(f"checkpoint is {saved.model.mode}, not {cfg.model.mode}", last)
        for item in resume_overrides:
            if not item.strip().startswith("train."):
                raise TLNetError(f"cannot change {item.split('=')[0].strip()} when resuming (the checkpoint fixes the "
                                 "model); only train.* settings can be overridden", last)
            apply_override(saved, item)
        validate(saved)
        cfg = saved
        if resume_overrides:
            (out / "config.json").write_text(cfg.to_json())
    # from here on cfg is the run's configuration (the checkpoint's one on resume)
    torch.manual_seed(cfg.train.seed)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    device = resolve_device(cfg.train.device)
    stereo = cfg.model.mode == "stereo"
    ds = KittiDataset(data_root, split, stereo=stereo)
    if not resume:
        if len(cfg.model.classes) != 1:
            raise TLNetError("only one class per model is supported (model.classes)")
        cfg.model.anchor_size = class_mean_size(ds, cfg.model.classes[0])
        (out / "config.json").write_text(cfg.to_json())
    model = TLNet(cfg.model).to(device)
    model.set_precision(cfg.train.precision, cfg.train.channels_last)
    scaler = amp.grad_scaler(model.precision, device)
    total = int(sum(cfg.train.stage_iters))
    start = 0
    optimizer = make_optimizer(model, cfg, 1)
    if state is not None:
        model.load_state_dict(state["model"])
        start = int(state["iteration"])
        optimizer = make_optimizer(model, cfg, stage_of(start, cfg.train.stage_iters) if start < total else 4)
        if type(optimizer).__name__ == state["optimizer_kind"]:
            optimizer.load_state_dict(state["optimizer"])
        if scaler is not None and state.get("grad_scaler"):
            scaler.load_state_dict(state["grad_scaler"])
        torch.set_rng_state(state["torch_rng"])
        if state["cuda_rng"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])
    names = set(cfg.model.classes)
    eligible = [i for i, fid in enumerate(ds.ids)
                if not cfg.train.skip_empty or any(t in names for t in ds.labels(fid).types)]
    if not eligible:
        raise TLNetError(f"no frame of the split has a {'/'.join(names)} object", ds.split_file)
    cache = FrameCache(ds, cfg.model)
    stop = total if max_iterations is None else min(total, start + max_iterations)
    model.train()
    smoothed = {}
    skipped = int(state["extra"].get("skipped_steps", 0)) if state is not None else 0  # fp16 steps skipped
    streak = 0  # consecutive skipped steps
    t0 = time.time()
    bar = tqdm(range(start, stop), initial=start, total=total, desc=f"train {cfg.model.mode}", unit="it",
               disable=not progress, dynamic_ncols=True)
    val_rows = []

    orders = {}

    def frame_index(it):
        epoch, pos = divmod(it, len(eligible))
        if epoch not in orders:
            orders[epoch] = np.random.default_rng([cfg.train.seed, epoch]).permutation(len(eligible))
        return eligible[orders[epoch][pos]]

    frames = frame_stream(cache, [(it, frame_index(it)) for it in range(start, stop)], cfg.train.workers)
    for it, inp in zip(bar, (inp for _, inp in frames)):
        stage = stage_of(it, cfg.train.stage_iters)
        if stage == 4 and not isinstance(optimizer, torch.optim.SGD):
            optimizer = make_optimizer(model, cfg, 4)
        rng = np.random.default_rng([cfg.train.seed, 1_000_003, it])
        if cfg.train.flip > 0 and rng.random() < cfg.train.flip:
            inp = inp.flip()
        losses = model.forward_train(inp, stage, rng)
        loss = sum(losses.values())
        # with fp16 an overflow is the GradScaler's to skip (it lowers the scale); a loss that
        # stays non-finite, or any in fp32/bf16, is a real problem
        if not torch.isfinite(loss) and (scaler is None or streak >= MAX_SKIPPED_IN_A_ROW):
            raise TLNetError(f"loss became {float(loss)} at iteration {it} (frame {inp.frame_id}); "
                             "lower train.lr or check the data", out)
        optimizer.zero_grad(set_to_none=True)
        if scaler is None:
            loss.backward()
        else:
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)  # clip (below) and the skip test see the true gradients
        if cfg.train.grad_clip > 0:
            for p in model.parameters():
                if p.grad is not None:
                    torch.nn.utils.clip_grad_norm_(p, cfg.train.grad_clip)
        if scaler is None:
            optimizer.step()
        else:
            scale = scaler.get_scale()
            scaler.step(optimizer)
            scaler.update()
            dropped = scaler.get_scale() < scale  # the scale only drops on a skipped step
            skipped += int(dropped)
            streak = streak + 1 if dropped else 0
        for k, v in losses.items():
            v = float(v.detach())
            smoothed[k] = 0.9 * smoothed.get(k, v) + 0.1 * v
        done = it + 1
        if done % cfg.train.log_every == 0 or done == stop:
            bar.set_postfix({"stage": STAGE_NAMES[stage - 1], **{k[:9]: f"{v:.3f}" for k, v in smoothed.items()},
                             **({"skipped": skipped} if scaler is not None else {})})
            _log_row(out / "metrics.csv", {"iteration": done, "stage": stage, "seconds": round(time.time() - t0, 2),
                                           **{k: f"{float(losses.get(k, torch.zeros(())).detach()):.5f}" for k in (
                                               "objectness", "rpn_cls", "rpn_reg", "refine_cls", "refine_box",
                                               "refine_ori")},
                                           "precision": model.precision, "skipped_steps": skipped})
        if done % cfg.train.checkpoint_every == 0 or done == stop:
            save_checkpoint(last, model, optimizer, cfg, done, scaler=scaler,
                            extra={"precision": model.precision, "skipped_steps": skipped})
        if val_split and cfg.train.val_every and done % cfg.train.val_every == 0 and done < total and stage >= 3:
            val_rows.append(_validate(model, cfg, data_root, val_split, out, done))
            model.train()
    bar.close()
    seconds = time.time() - t0
    if stop == total:
        save_checkpoint(out / "final.pt", model, optimizer, cfg, total, scaler=scaler,
                        extra={"precision": model.precision, "skipped_steps": skipped})
        if val_split:
            val_rows.append(_validate(model, cfg, data_root, val_split, out, total))
    return {"iterations": stop - start, "seconds": seconds, "iterations_per_second": (stop - start) / max(seconds, 1e-9),
            "losses": smoothed, "val": val_rows, "config": cfg, "precision": model.precision,
            "skipped_steps": skipped}


def _validate(model, cfg: Config, data_root, split: str, out: Path, iteration: int) -> dict:
    """AP on the first ``train.val_frames`` frames of a split, logged to val.csv."""
    from .evaluation import evaluate
    from .inference import predict_dataset

    ds = KittiDataset(data_root, split, stereo=cfg.model.mode == "stereo")
    ids = ds.ids[: cfg.train.val_frames] if cfg.train.val_frames else ds.ids
    ds.ids = ids
    gts, dets = [], []
    for fid, objects in predict_dataset(model, ds, progress=False):
        gts.append(ds.labels(fid))
        dets.append(objects)
    res = evaluate(gts, dets, classes=tuple(cfg.model.classes))
    cls = cfg.model.classes[0]
    row = {"iteration": iteration, "frames": len(ids)}
    for metric, thr in (("3d", "0.5"), ("bev", "0.5"), ("3d", "0.7"), ("loc", "1.0")):
        row[f"{metric}@{thr}_moderate_R11"] = round(res[cls][metric][thr]["R11"]["moderate"], 2)
    _log_row(out / "val.csv", row)
    return row


__all__ = ["train", "stage_of", "save_checkpoint", "load_checkpoint_file", "class_mean_size"]
