"""Staged training (paper): objectness -> + RPN -> + refinement (Adam) -> SGD fine-tuning.

A run folder holds::

    RUN/config.json       the resolved configuration (also inside every checkpoint)
    RUN/last.pt           latest checkpoint (tlnet.checkpoint; every iteration a multiple of
                          train.checkpoint_every, and the last one of a call)
    RUN/final.pt          checkpoint after the last iteration
    RUN/metrics.csv       losses per logged iteration
    RUN/val.csv           validation AP (when a validation split is given)

Every file is written atomically (tlnet.atomic), the CSV logs by rewriting them whole.
``--resume`` first drops the log rows of iterations after last.pt's (an interrupted run
logged them, and the resumed run logs them again), so a log never repeats an iteration.

Determinism: frame order comes from (seed, epoch), mini-batch sampling from
(seed, iteration), and the torch RNG state (dropout) is saved in each checkpoint, so
``--resume`` continues with exactly the step an uninterrupted run would take next.
"""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path

import numpy as np
import torch

from .atomic import atomic_write_text
from .checkpoint import (
    check_resumable, checkpoint_config, load_checkpoint_file, load_weights, resolve_device, save_checkpoint,
)
from .config import Config, apply_override, validate
from .data.dataset import KittiDataset
from .errors import TLNetError
from .inference import predict_dataset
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


def make_optimizer(model, cfg: Config, stage: int):
    t = cfg.train
    if stage >= 4:
        return torch.optim.SGD(model.parameters(), lr=t.sgd_lr, momentum=t.sgd_momentum, weight_decay=t.weight_decay,
                               foreach=True)
    return torch.optim.Adam(model.parameters(), lr=t.lr, weight_decay=t.weight_decay, foreach=True)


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


def _read_csv_text(path: Path) -> str:
    if not path.exists():
        return ""
    with open(path, newline="", encoding="utf-8") as fh:  # keep the file's own line endings
        return fh.read()


def _log_row(path: Path, row: dict) -> None:
    """Add ``row`` to a CSV log by rewriting the file atomically (the logs are small: a few
    hundred rows): a crash mid-write leaves the previous rows, never a torn last line. A row
    already logged for the same iteration is replaced (a finished run resumed validates again)."""
    text = _read_csv_text(path)
    fields = list(row)
    rows = list(csv.reader(io.StringIO(text))) if text else []
    if rows:  # a run resumed by an older version keeps its file's columns
        fields = rows[0] or fields
        if "iteration" in fields:
            col = fields.index("iteration")
            rows = [rows[0]] + [r for r in rows[1:] if len(r) <= col or r[col] != str(row.get("iteration"))]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerows(rows if rows else [fields])
    csv.DictWriter(buf, fieldnames=fields, extrasaction="ignore").writerow(row)
    atomic_write_text(path, buf.getvalue())


def _drop_rows_after(path: Path, iteration: int) -> None:
    """Remove the rows of a CSV log whose ``iteration`` is beyond ``iteration``.

    A run that stopped between checkpoints had logged rows for iterations the checkpoint
    does not hold; the resumed run logs them again, so without this they would appear
    twice. Rows that do not parse (a line torn by an older, non-atomic writer) go too.
    """
    if not path.exists():
        return
    rows = list(csv.reader(io.StringIO(_read_csv_text(path))))
    if not rows or "iteration" not in rows[0]:
        return
    col = rows[0].index("iteration")

    def keep(r):
        try:
            return len(r) == len(rows[0]) and int(r[col]) <= iteration
        except ValueError:
            return False

    kept = [rows[0]] + [r for r in rows[1:] if keep(r)]
    if len(kept) == len(rows):
        return
    buf = io.StringIO()
    csv.writer(buf).writerows(kept)
    atomic_write_text(path, buf.getvalue())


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
    if not resume:
        resolve_device(cfg.train.device, "train.device")  # a bad device fails before the run folder is made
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
        check_resumable(state, last)
        saved = checkpoint_config(state, last)
        if saved.model.mode != cfg.model.mode:
            raise TLNetError(f"checkpoint is {saved.model.mode}, not {cfg.model.mode}", last)
        for item in resume_overrides:
            if not item.strip().startswith("train."):
                raise TLNetError(f"cannot change {item.split('=')[0].strip()} when resuming (the checkpoint fixes the "
                                 "model); only train.* settings can be overridden", last)
            apply_override(saved, item)
        validate(saved)
        cfg = saved
    # from here on cfg is the run's configuration (the checkpoint's one on resume)
    device = resolve_device(cfg.train.device, "train.device")
    if resume and resume_overrides:
        atomic_write_text(out / "config.json", cfg.to_json())
    torch.manual_seed(cfg.train.seed)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    stereo = cfg.model.mode == "stereo"
    ds = KittiDataset(data_root, split, stereo=stereo)
    if not resume:
        if len(cfg.model.classes) != 1:
            raise TLNetError("only one class per model is supported (model.classes)")
        cfg.model.anchor_size = class_mean_size(ds, cfg.model.classes[0])
        validate(cfg)  # the size comes from the labels: a degenerate set must not reach the checkpoints
        atomic_write_text(out / "config.json", cfg.to_json())
    model = TLNet(cfg.model).to(device)
    model.set_precision(cfg.train.precision, cfg.train.channels_last)
    scaler = amp.grad_scaler(model.precision, device)
    total = int(sum(cfg.train.stage_iters))
    start = 0
    optimizer = make_optimizer(model, cfg, 1)
    if state is not None:
        load_weights(model, state, last, cfg)
        start = int(state["iteration"])
        optimizer = make_optimizer(model, cfg, stage_of(start, cfg.train.stage_iters) if start < total else 4)
        if type(optimizer).__name__ == state["optimizer_kind"]:
            try:
                optimizer.load_state_dict(state["optimizer"])
            except (ValueError, KeyError, TypeError, AttributeError) as exc:
                raise TLNetError(f"the optimizer state does not fit this model ({type(exc).__name__}: "
                                 f"{str(exc).splitlines()[0] if str(exc) else ''})", last) from None
        try:
            if scaler is not None and state.get("grad_scaler"):
                scaler.load_state_dict(state["grad_scaler"])
            torch.set_rng_state(state["torch_rng"])
            if state.get("cuda_rng") and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(state["cuda_rng"])
        except (TypeError, ValueError, RuntimeError, AttributeError, IndexError) as exc:
            raise TLNetError(f"the checkpoint's random-number or gradient-scaler state is unusable "
                             f"({type(exc).__name__})", last) from None
        # rows an interrupted run logged after this checkpoint are logged again below
        for log in ("metrics.csv", "val.csv"):
            _drop_rows_after(out / log, start)
    names = set(cfg.model.classes)
    eligible = [i for i, fid in enumerate(ds.ids)
                if not cfg.train.skip_empty or any(t in names for t in ds.labels(fid).types)]
    if not eligible:
        raise TLNetError(f"no frame of the split has a {'/'.join(names)} object", ds.split_file)
    cache = FrameCache(ds, cfg.model)
    stop = total if max_iterations is None else min(total, start + max_iterations)
    model.train()
    smoothed = {}
    skipped = int((state.get("extra") or {}).get("skipped_steps", 0)) if state is not None else 0  # fp16 steps skipped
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


# save_checkpoint, load_checkpoint_file and resolve_device live in tlnet.checkpoint; the names stay
# importable from here for existing callers
__all__ = ["train", "stage_of", "save_checkpoint", "load_checkpoint_file", "resolve_device", "class_mean_size"]
