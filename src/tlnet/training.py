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

Batches and processes: a step takes ``train.batch_size`` frames per process, and under
torchrun (tlnet.distributed) K processes share it: the step's global batch is the next
K * batch_size frames of the frame order, rank r takes places r, r + K, ... of it, and
each frame's random draws (flip, anchor and proposal sampling) are keyed by (seed,
iteration, place), so the split does not change the step. The backbone runs a process's
frames as one batch; the losses are averaged over the global batch. ``stage_iters``
counts steps.

Determinism: frame order comes from (seed, epoch), mini-batch sampling from
(seed, iteration[, place]), and the torch RNG state (dropout) of every rank is saved in
each checkpoint, so ``--resume`` continues with exactly the step an uninterrupted run
would take next (with as many processes as before).
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .atomic import atomic_write_text
from . import distributed, provenance
from .checkpoint import (
    check_resumable, checkpoint_config, init_weights, load_checkpoint_file, load_weights, resolve_device,
    save_checkpoint,
)
from .config import Config, apply_override, validate
from .data.dataset import KittiDataset
from .errors import TLNetError
from .inference import predict_dataset
from .model import precision as amp
from .model.detector import TLNet, make_input
from .model.inputs import Targets
from .model.losses import LOSS_NAMES

STAGE_NAMES = ("objectness", "rpn", "refinement", "sgd")
MAX_SKIPPED_IN_A_ROW = 50  # fp16: consecutive overflowing steps after which the loss is reported


def stage_of(iteration: int, stage_iters) -> int:
    """1-based stage of a 0-based iteration under the schedule ``stage_iters``."""
    edges = np.cumsum(stage_iters)
    for k, edge in enumerate(edges):
        if iteration < edge:
            return k + 1
    return len(stage_iters)


def class_mean_size(ds: KittiDataset, cls) -> tuple:
    """Mean (h, w, l) of objects of class ``cls`` over the labels of a split; for a sequence
    of classes their means one after the other (the flat ``model.anchor_size``)."""
    if not isinstance(cls, str):
        return tuple(v for c in cls for v in class_mean_size(ds, c))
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
          progress: bool = True, max_iterations: int | None = None, resume_overrides=(), init=None) -> dict:
    """Train a detector; returns a summary dict (iterations, seconds, last losses, val AP).

    ``init``: a checkpoint whose weights a new run starts from (every tensor whose name and
    shape match, :func:`tlnet.checkpoint.init_weights`; e.g. TLNet from a mono model); the
    run's own schedule, optimiser and random state start fresh, and its provenance records it.

    ``max_iterations`` stops early (tests, benchmarks); the schedule itself is unchanged.
    On ``resume`` the configuration saved in the checkpoint is used; ``resume_overrides``
    (``train.key=value`` strings, e.g. a longer ``train.stage_iters``) are applied to it,
    while ``model.*`` overrides are refused because the saved weights fix the model.
    """
    out = Path(out_dir)
    if not resume:
        resolve_device(cfg.train.device, "train.device")  # a bad device fails before the run folder is made
    init_state = None
    if init is not None:
        if resume:
            raise TLNetError("--init starts a new run; a resumed run continues from its own last.pt", out)
        init_state = (Path(init), load_checkpoint_file(init))  # a bad file fails before the run folder is made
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
    ctx, device = distributed.setup(cfg.train.device)
    try:
        if state is not None:
            # the frame order is cut into steps of the global batch: another size would skip or repeat frames
            extra = state.get("extra") or {}
            was = (int(extra.get("world_size", 1)), int(extra.get("batch_size", 1)))
            if was[0] * was[1] != ctx.world * cfg.train.batch_size:
                raise TLNetError(f"the run was trained with {was[0]} process(es) x {was[1]} frame(s) per step; "
                                 f"resume it with the same global batch (now {ctx.world} x {cfg.train.batch_size})",
                                 last)
        return _train(cfg, ctx, device, data_root, split, out, state, val_split, progress, max_iterations,
                      bool(resume and resume_overrides), init_state)
    finally:
        distributed.teardown(ctx)


class WeightAverage:
    """An exponential moving average of a model's floating-point weights (``train.ema``),
    updated after every optimiser step; the run's final.pt holds it. Why: a short run's last
    step lands anywhere in the noise of its last few hundred steps, and the average does not.
    The decay warms up as (1 + n) / (10 + n) over the first updates n, so that a run started
    from another model's weights soon forgets them. Other tensors are the model's own."""

    def __init__(self, model, decay: float, state: dict | None = None):
        self.decay = float(decay)
        own = {k: v for k, v in model.state_dict().items() if v.is_floating_point()}
        if state is None:
            self.updates, saved = 0, own
        else:
            self.updates, saved = state["updates"], state["weights"]
            if not isinstance(self.updates, int) or self.updates < 0 or not isinstance(saved, dict) or \
                    set(saved) != set(own) or any(tuple(saved[k].shape) != tuple(v.shape) for k, v in own.items()):
                raise ValueError("the weight average does not hold this model's weights")
        # on the model's device (a checkpoint loads onto the CPU), float32 whatever the precision
        self.weights = {k: saved[k].detach().to(device=v.device, dtype=torch.float32).clone() for k, v in own.items()}

    @torch.no_grad()
    def update(self, model) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        for k, v in model.state_dict().items():
            if k in self.weights:
                self.weights[k].mul_(d).add_(v.detach().float(), alpha=1.0 - d)

    def state(self) -> dict:
        return {"updates": self.updates, "weights": self.weights}

    def averaged_state(self, model) -> dict:
        """``model``'s state_dict with the averaged weights in place of its own."""
        return {k: self.weights[k].to(v.dtype) if k in self.weights else v for k, v in model.state_dict().items()}


def _frame_rng(seed: int, iteration: int, place: int, global_batch: int) -> np.random.Generator:
    """The generator of one frame's random draws in a step: keyed by its place in the step's
    global batch (one frame per step keeps the key of earlier versions, so their runs repeat)."""
    key = [seed, 1_000_003, iteration] if global_batch == 1 else [seed, 1_000_003, iteration, place]
    return np.random.default_rng(key)


@dataclass
class _Run:
    """What the steps of one :func:`_train` call share: the run's fixed parts and the
    counters its steps update."""

    cfg: Config
    ctx: object
    device: object
    out: Path
    data_root: object
    val_split: str | None
    model: TLNet
    net: object  # the model, wrapped for DDP under torchrun
    optimizer: object
    scaler: object  # a GradScaler for fp16, else None
    record: dict  # this call's provenance entry
    clock: float  # when it began (time.time())
    total: int  # iterations of the whole schedule
    stop: int  # iteration this call stops at
    global_batch: int  # frames per step over all ranks
    skipped: int  # fp16 steps skipped
    average: WeightAverage | None = None  # train.ema
    streak: int = 0  # consecutive skipped steps
    smoothed: dict = field(default_factory=dict)
    val_rows: list = field(default_factory=list)


def _train(cfg: Config, ctx, device, data_root, split, out: Path, state, val_split, progress, max_iterations,
           rewrite_config: bool, init_state=None) -> dict:
    from tqdm import tqdm

    main = ctx.main
    if main and rewrite_config:
        atomic_write_text(out / "config.json", cfg.to_json())
    torch.manual_seed(cfg.train.seed)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    ds = KittiDataset(data_root, split, stereo=cfg.model.mode == "stereo")
    if state is None:
        _set_anchor_size(cfg, ds, out, main)
    model, scaler = _make_model(cfg, ctx, device)
    initialised = init_weights(model, init_state[1], init_state[0]) if init_state is not None else None
    total = int(sum(cfg.train.stage_iters))
    start = 0
    optimizer = make_optimizer(model, cfg, 1)
    if state is not None:
        start, optimizer = _resume(state, out, model, scaler, cfg, ctx, device, total)
    net = distributed.wrap(model, ctx)
    record, clock = _start_record(out, device, model, cfg, start, main, initialised)
    eligible = _eligible_frames(ds, cfg)
    cache = FrameCache(ds, cfg.model)
    stop = total if max_iterations is None else min(total, start + max_iterations)
    model.train()
    skipped = int((state.get("extra") or {}).get("skipped_steps", 0)) if state is not None else 0
    average = None
    if cfg.train.ema > 0:
        saved = state.get("weight_average") if state is not None else None
        if state is not None and saved is None and main:  # e.g. --set train.ema=D added on resume
            print(f"notice: {out / 'last.pt'} holds no weight average; it starts from the resumed weights",
                  flush=True)
        try:
            average = WeightAverage(model, cfg.train.ema, saved)
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise TLNetError(f"the checkpoint's weight average does not fit this model ({type(exc).__name__})",
                             out / "last.pt") from None
    run = _Run(cfg, ctx, device, out, data_root, val_split, model, net, optimizer, scaler, record, clock, total,
               stop, ctx.world * cfg.train.batch_size, skipped, average)
    t0 = time.time()
    bar = tqdm(range(start, stop), initial=start, total=total, desc=f"train {cfg.model.mode}", unit="it",
               disable=not (progress and main), dynamic_ncols=True)
    jobs = _frame_jobs(cfg, eligible, ctx, start, stop, run.global_batch)
    for it, (_, batch) in zip(bar, _batches(cache, jobs, cfg.train.workers, cfg.train.batch_size)):
        stage, step_losses = _step(run, it, batch)
        _after_step(run, it + 1, stage, step_losses, bar, t0)
    bar.close()
    seconds = time.time() - t0
    _finish(run)
    return {"iterations": stop - start, "seconds": seconds, "iterations_per_second": (stop - start) / max(seconds, 1e-9),
            "frames_per_second": (stop - start) * run.global_batch / max(seconds, 1e-9), "losses": run.smoothed,
            "val": run.val_rows, "config": cfg, "precision": model.precision, "skipped_steps": run.skipped,
            "world_size": ctx.world, "batch_size": cfg.train.batch_size}


def _set_anchor_size(cfg: Config, ds: KittiDataset, out: Path, main: bool) -> None:
    """A new run's anchor size: the mean size of its classes in the training labels,
    written with the configuration to RUN/config.json."""
    cfg.model.anchor_size = class_mean_size(ds, cfg.model.classes)
    validate(cfg)  # the size comes from the labels: a degenerate set must not reach the checkpoints
    if main:
        atomic_write_text(out / "config.json", cfg.to_json())


def _make_model(cfg: Config, ctx, device) -> tuple:
    """(model on ``device`` at the run's precision, its GradScaler or None)."""
    model = TLNet(cfg.model).to(device)
    model.set_precision(cfg.train.precision, cfg.train.channels_last, notice=ctx.main)
    if ctx.rank > 0:  # its own dropout masks (the weights come from rank 0 through DDP)
        torch.manual_seed((cfg.train.seed * 1_000_003 + ctx.rank) % 2 ** 63)
    scaler = amp.grad_scaler(model.precision, device)
    return model, scaler


def _resume(state: dict, out: Path, model, scaler, cfg: Config, ctx, device, total: int) -> tuple:
    """Put last.pt's weights, optimizer, gradient-scaler and random-number states into this
    run and drop the log rows after it; returns (iteration to continue from, optimizer)."""
    last = out / "last.pt"
    load_weights(model, state, last, cfg)
    start = int(state["iteration"])
    optimizer = make_optimizer(model, cfg, stage_of(start, cfg.train.stage_iters) if start < total else 4)
    if type(optimizer).__name__ == state["optimizer_kind"]:
        try:
            optimizer.load_state_dict(state["optimizer"])
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise TLNetError(f"the optimizer state does not fit this model ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''})", last) from None
    _restore_rng(state, last, scaler, cfg, ctx, device, start)
    # rows an interrupted run logged after this checkpoint are logged again below
    if ctx.main:
        for log in ("metrics.csv", "val.csv"):
            _drop_rows_after(out / log, start)
    return start, optimizer


def _restore_rng(state: dict, last: Path, scaler, cfg: Config, ctx, device, start: int) -> None:
    """The checkpoint's gradient-scaler state and this rank's random-number state."""
    try:
        if scaler is not None and state.get("grad_scaler"):
            scaler.load_state_dict(state["grad_scaler"])
        ranks = state.get("rank_rng") or []
        if ctx.distributed and len(ranks) == ctx.world:
            distributed.set_rng(ranks[ctx.rank], device)
        elif ctx.main:
            torch.set_rng_state(state["torch_rng"])
            if state.get("cuda_rng") and torch.cuda.is_available():
                torch.cuda.set_rng_state_all(state["cuda_rng"])
        else:  # resumed with another number of processes: dropout continues from a fresh key
            torch.manual_seed((cfg.train.seed * 1_000_003 + ctx.rank + 7919 * start) % 2 ** 63)
    except (TypeError, ValueError, RuntimeError, AttributeError, IndexError) as exc:
        raise TLNetError(f"the checkpoint's random-number or gradient-scaler state is unusable "
                         f"({type(exc).__name__})", last) from None


def _start_record(out: Path, device, model, cfg: Config, start: int, main: bool, initialised=None) -> tuple:
    """(this call's provenance entry, its start time); rank 0 adds the entry to the run's.
    ``initialised``: what :func:`tlnet.checkpoint.init_weights` took, for a run started with
    ``--init``."""
    # what produced this run (one entry per tlnet train call; a resumed run adds one)
    record = {**provenance.collect(device, model.precision), "iterations_from": start, "iterations_to": start,
              "wall_s": 0.0, "config": cfg.to_dict()}
    if initialised is not None:
        record["init"] = initialised
    clock = time.time()
    if main:
        provenance.append_run(out, record)
    return record, clock


def _eligible_frames(ds: KittiDataset, cfg: Config) -> list:
    """Indices of the frames to train on (with ``train.skip_empty``: those holding an object
    of the model's classes)."""
    names = set(cfg.model.classes)
    eligible = [i for i, fid in enumerate(ds.ids)
                if not cfg.train.skip_empty or any(t in names for t in ds.labels(fid).types)]
    if not eligible:
        raise TLNetError(f"no frame of the split has a {'/'.join(names)} object", ds.split_file)
    return eligible


def _frame_jobs(cfg: Config, eligible: list, ctx, start: int, stop: int, global_batch: int) -> list:
    """This rank's [((iteration, place), frame index), ...] for iterations [start, stop)."""
    orders = {}

    def frame_index(position):
        """Frame of a place in the run's frame order (epoch after epoch of permutations)."""
        epoch, pos = divmod(position, len(eligible))
        if epoch not in orders:
            orders[epoch] = np.random.default_rng([cfg.train.seed, epoch]).permutation(len(eligible))
        return eligible[orders[epoch][pos]]

    # this rank's places in each step's global batch, and the frames there
    places = range(ctx.rank, global_batch, ctx.world)
    return [((it, j), frame_index(it * global_batch + j)) for it in range(start, stop) for j in places]


def _batches(cache: FrameCache, jobs: list, workers: int, per_rank: int):
    """Yield (iteration, [(place, FrameInput), ...]) of ``per_rank`` frames per step."""
    batch = []
    for (it, j), inp in frame_stream(cache, jobs, workers):
        batch.append((j, inp))
        if len(batch) == per_rank:
            yield it, batch
            batch = []


def _step(run: _Run, it: int, batch: list) -> tuple:
    """One optimisation step on this rank's ``batch`` [(place, FrameInput), ...]; returns
    (stage, {loss name: the term averaged over every rank's frames})."""
    cfg = run.cfg
    stage = stage_of(it, cfg.train.stage_iters)
    if stage == 4 and not isinstance(run.optimizer, torch.optim.SGD):
        run.optimizer = make_optimizer(run.model, cfg, 4)
    frames, targets = [], []
    for j, inp in batch:
        rng = _frame_rng(cfg.train.seed, it, j, run.global_batch)
        if cfg.train.flip > 0 and rng.random() < cfg.train.flip:
            inp = inp.flip()
        frames.append(inp)
        targets.append(Targets.of(inp, rng))
    losses = run.net(frames, targets, stage=stage)
    loss = sum(losses.values())
    # the step's loss terms averaged over every rank's frames: what is logged, and one
    # finiteness test all ranks agree on
    terms = distributed.mean(run.ctx, torch.stack([v.detach().float() for v in losses.values()]))
    step_losses = dict(zip(losses, terms.tolist()))
    finite = bool(torch.isfinite(terms).all())
    # with fp16 an overflow is the GradScaler's to skip (it lowers the scale); a loss that
    # stays non-finite, or any in fp32/bf16, is a real problem
    if not finite and (run.scaler is None or run.streak >= MAX_SKIPPED_IN_A_ROW):
        raise TLNetError(f"loss became {sum(step_losses.values())} at iteration {it} (frames "
                         f"{', '.join(f.frame_id for f in frames)}); lower train.lr or check the data", run.out)
    _optimise(run, loss)
    if run.average is not None:
        run.average.update(run.model)
    for k, v in step_losses.items():
        run.smoothed[k] = 0.9 * run.smoothed.get(k, v) + 0.1 * v
    return stage, step_losses


def _optimise(run: _Run, loss) -> None:
    """Backward pass, optional per-parameter gradient clipping, optimizer step (through the
    GradScaler for fp16, counting the steps it skips)."""
    optimizer, scaler = run.optimizer, run.scaler
    optimizer.zero_grad(set_to_none=True)
    if scaler is None:
        loss.backward()
    else:
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)  # clip (below) and the skip test see the true gradients
    if run.cfg.train.grad_clip > 0:
        for p in run.model.parameters():
            if p.grad is not None:
                torch.nn.utils.clip_grad_norm_(p, run.cfg.train.grad_clip)
    if scaler is None:
        optimizer.step()
    else:
        scale = scaler.get_scale()
        scaler.step(optimizer)
        scaler.update()
        dropped = scaler.get_scale() < scale  # the scale only drops on a skipped step
        run.skipped += int(dropped)
        run.streak = run.streak + 1 if dropped else 0


def _after_step(run: _Run, done: int, stage: int, step_losses: dict, bar, t0: float) -> None:
    """Log, checkpoint and validate after ``done`` iterations, each when it is due."""
    cfg, model = run.cfg, run.model
    if run.ctx.main and (done % cfg.train.log_every == 0 or done == run.stop):
        bar.set_postfix({"stage": STAGE_NAMES[stage - 1], **{k[:9]: f"{v:.3f}" for k, v in run.smoothed.items()},
                         **({"skipped": run.skipped} if run.scaler is not None else {})})
        _log_row(run.out / "metrics.csv", {"iteration": done, "stage": stage, "seconds": round(time.time() - t0, 2),
                                           **{k: f"{step_losses.get(k, 0.0):.5f}" for k in LOSS_NAMES},
                                           "precision": model.precision, "skipped_steps": run.skipped})
    if done % cfg.train.checkpoint_every == 0 or done == run.stop:
        _checkpoint(run.out / "last.pt", model, run.optimizer, cfg, done, run.scaler, run.skipped, run.ctx,
                    run.device, run.record, run.clock, run.average)
    if (run.val_split and cfg.train.val_every and done % cfg.train.val_every == 0 and done < run.total
            and stage >= 3):
        if run.ctx.main:
            run.val_rows.append(_validate(model, cfg, run.data_root, run.val_split, run.out, done))
        distributed.barrier(run.ctx)
        model.train()


def _finish(run: _Run) -> None:
    """At the end of the schedule: RUN/final.pt and the last validation."""
    if run.stop == run.total:
        if run.average is not None:  # final.pt, and the last validation, are the averaged weights
            run.model.load_state_dict(run.average.averaged_state(run.model))
        _checkpoint(run.out / "final.pt", run.model, run.optimizer, run.cfg, run.total, run.scaler, run.skipped,
                    run.ctx, run.device, run.record, run.clock)
        if run.val_split and run.ctx.main:
            run.val_rows.append(_validate(run.model, run.cfg, run.data_root, run.val_split, run.out, run.total))
    distributed.barrier(run.ctx)


def _checkpoint(path: Path, model, optimizer, cfg: Config, iteration: int, scaler, skipped: int, ctx,
                device, record: dict, clock: float, average: WeightAverage | None = None) -> None:
    """Rank 0 writes the checkpoint (with every rank's RNG state under torchrun, the weight
    average, and the run's provenance record, brought up to date) and RUN/provenance.json;
    all ranks take part in gathering the RNG states."""
    rank_rng = distributed.gather_rng(ctx, device) if ctx.distributed else None
    if ctx.main:
        record.update(iterations_to=int(iteration), wall_s=round(time.time() - clock, 1))
        save_checkpoint(path, model, optimizer, cfg, iteration, scaler=scaler, rank_rng=rank_rng,
                        extra={"precision": model.precision, "skipped_steps": skipped, "world_size": ctx.world,
                               "batch_size": cfg.train.batch_size}, provenance=record,
                        weight_average=average.state() if average is not None else None)
        provenance.append_run(path.parent, record)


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
    row = {"iteration": iteration, "frames": len(ids)}
    for k, cls in enumerate(cfg.model.classes):
        prefix = "" if k == 0 else f"{cls}_"  # the first class keeps the single-class columns
        for metric, thr in (("3d", "0.5"), ("bev", "0.5"), ("3d", "0.7"), ("loc", "1.0")):
            if thr in res[cls][metric]:
                row[f"{prefix}{metric}@{thr}_moderate_R11"] = round(res[cls][metric][thr]["R11"]["moderate"], 2)
    _log_row(out / "val.csv", row)
    return row


# save_checkpoint, load_checkpoint_file and resolve_device live in tlnet.checkpoint; the names stay
# importable from here for existing callers
__all__ = ["train", "stage_of", "save_checkpoint", "load_checkpoint_file", "resolve_device", "class_mean_size"]
