"""Checkpoint files and device names: the one place tlnet reads and writes ``.pt`` files.

A checkpoint (format ``tlnet-checkpoint-2``) is a dict saved with :func:`torch.save`::

    format          "tlnet-checkpoint-2" (or -1, below)
    mode            "mono" | "stereo" (also in the config; kept for quick inspection)
    config          Config.to_dict(): nested dicts of str/int/float/bool and tuples
    iteration       int, iterations done
    model           state dict: name -> float32 tensor (whatever train.precision)
    optimizer       the optimizer's state dict (tensors, numbers, tuples, lists)
    optimizer_kind  "Adam" | "SGD"
    torch_rng       uint8 tensor (torch.get_rng_state)
    cuda_rng        list of uint8 tensors, empty without CUDA
    rank_rng        (torchrun runs) every rank's RNG state, list of uint8 tensors in rank
                    order (tlnet.distributed.gather_rng); absent in one-process runs
    provenance      (from 0.1.0 on) what produced it: commit, libraries, threads, device,
                    precision, command, wall time (tlnet.provenance); absent in older files
    extra           small dict of numbers and strings (precision, skipped fp16 steps)
    grad_scaler     the GradScaler's state dict (numbers) or None
    weight_average  (runs with train.ema) {"updates": int, "weights": name -> float32 tensor}:
                    the running average, so that a resumed run continues it; absent else

Safety: a ``.pt`` file is a pickle, and an ordinary ``torch.load`` runs whatever code a
pickled object names. Checkpoints are downloaded and shared, so they are read with
``torch.load(..., weights_only=True)`` only: its unpickler builds tensors, containers and
plain values and refuses every other global before anything is called. The writer keeps
to those types (checked before saving), so every checkpoint tlnet writes reads back.

Old checkpoints: the layout above is the one tlnet has always written, and it never
held anything but tensors and plain values (every checkpoint of the project's runs was
checked to load with ``weights_only=True``). The format tag says how the model maps a
projected pixel coordinate into its input: ``tlnet-checkpoint-2`` keeps pixel centres
(u -> (u + 0.5) * sx, :func:`tlnet.model.inputs.to_input_coords`), ``tlnet-checkpoint-1``
(every file written before) maps u -> u * sx, half an original pixel off, and is read
and resumed with that mapping, so its weights see what they were trained on. No
converter is needed, and no global (numpy's array
reconstruction, say) is added to torch's allow-list: a file that needs one did not come
from tlnet's writer and is refused with a one-line message, as is any other pickled
object. Keys added later (``grad_scaler``, ``extra`` entries, config settings, see
:data:`tlnet.config.LEGACY_VALUES`) have defaults for files that lack them.

Every problem (missing, truncated or foreign file, refused object, weights that do not
fit the model, a bad device name) is a :class:`TLNetError` of one line naming the file
or setting.
"""

from __future__ import annotations

import json
import re
import warnings
import zipfile
from pathlib import Path

import numpy as np
import torch

from .atomic import atomic_path
from .config import Config, config_from_dict
from .errors import TLNetError

FORMAT = "tlnet-checkpoint-2"
# format tag -> whether the model keeps pixel centres (TLNet.pixel_centres)
FORMATS = {"tlnet-checkpoint-1": False, "tlnet-checkpoint-2": True}
# what every reader needs; resuming also needs RESUME_KEYS
REQUIRED_KEYS = ("config", "model", "iteration")
RESUME_KEYS = ("optimizer", "optimizer_kind", "torch_rng")
_STALE_BATCHNORM = ("running_mean", "running_var", "num_batches_tracked")
_SHOWN = 3  # problem keys named in a message


# ------------------------------------------------------------------ devices

def resolve_device(name, setting: str = "device") -> torch.device:
    """The torch device for a device setting: "auto" (CUDA when present, else the CPU),
    "cpu", "cuda", "cuda:N" or "mps".

    ``setting`` names the option in messages (``train.device``, ``--device``). A name torch
    does not know, or a device this machine lacks, raises a one-line :class:`TLNetError`
    here, before any slow work, instead of a RuntimeError from the first ``.to(device)``.
    """
    raw = str(name)
    text = raw.strip().lower()
    if text == "auto":
        return torch.device("cuda" if _cuda_count() else "cpu")
    if re.fullmatch(r"cpu(:0)?", text):
        return torch.device("cpu")
    m = re.fullmatch(r"cuda(?::(\d+))?", text)
    if m:
        count = _cuda_count()
        if count == 0:
            raise TLNetError(f"{setting}: {raw!r} asked for but this machine has no CUDA device (use auto or cpu)")
        index = int(m.group(1) or 0)
        if index >= count:
            raise TLNetError(f"{setting}: {raw!r} asked for but this machine has {count} CUDA device"
                             f"{'s' if count > 1 else ''} (cuda:0{f'..cuda:{count - 1}' if count > 1 else ''})")
        return torch.device("cuda", index) if m.group(1) else torch.device("cuda")
    if text == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise TLNetError(f"{setting}: 'mps' asked for but this machine has no Apple GPU (use auto or cpu)")
        return torch.device("mps")
    raise TLNetError(f"{setting}: unknown device {raw!r} (use auto, cpu, cuda, cuda:N or mps)")


def _cuda_count() -> int:
    # a broken driver makes these warn or raise; either way there is no usable CUDA device
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.cuda.device_count() if torch.cuda.is_available() else 0
    except Exception:  # noqa: BLE001
        return 0


# ------------------------------------------------------------------ writing

def save_checkpoint(path, model, optimizer, cfg: Config, iteration: int, extra=None, scaler=None,
                    rank_rng=None, provenance=None, weight_average=None) -> None:
    """Write a checkpoint (layout in the module docstring) atomically: a crash leaves the
    previous file. Weights are float32 whatever ``train.precision`` (autocast never changes
    the stored parameters).

    ``extra``: a small dict of numbers and strings (numpy scalars become Python ones).
    Anything ``torch.load(weights_only=True)`` could not read back raises TypeError here,
    a bug in the caller, rather than an unreadable file later.
    """
    state = {
        "format": FORMAT if getattr(model, "pixel_centres", True) else "tlnet-checkpoint-1",
        "mode": cfg.model.mode,
        "config": cfg.to_dict(),
        "iteration": int(iteration),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "optimizer_kind": type(optimizer).__name__,
        "torch_rng": torch.get_rng_state(),
        "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "extra": {str(k): v.item() if isinstance(v, np.generic) else v for k, v in (extra or {}).items()},
        "grad_scaler": scaler.state_dict() if scaler is not None else None,
    }
    if rank_rng is not None:
        state["rank_rng"] = [t.clone() for t in rank_rng]
    if provenance is not None:
        state["provenance"] = dict(provenance)
    if weight_average is not None:  # train.ema: {"updates": n, "weights": {name: tensor}}, for --resume
        state["weight_average"] = weight_average
    _check_plain(state, "checkpoint")
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


_PLAIN = (str, int, float, bool, type(None), torch.Tensor, torch.Size, torch.dtype, torch.device)


def _check_plain(obj, where: str) -> None:
    """Raise TypeError naming the first value weights_only loading would refuse."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise TypeError(f"{where}: key {k!r} of type {type(k).__name__} cannot be stored in a checkpoint")
            _check_plain(v, f"{where}[{k!r}]")
    elif isinstance(obj, (list, tuple)) and type(obj) in (list, tuple):
        for i, v in enumerate(obj):
            _check_plain(v, f"{where}[{i}]")
    elif not isinstance(obj, _PLAIN) or (isinstance(obj, torch.Tensor) and type(obj) is not torch.Tensor
                                          and not isinstance(obj, torch.nn.Parameter)) \
            or (isinstance(obj, (str, int, float)) and type(obj) not in (str, int, float, bool)):
        # a subclass of a plain type (torch.__version__ is a TorchVersion str) pickles by its class
        raise TypeError(f"{where}: a {type(obj).__module__}.{type(obj).__name__} cannot be stored in a checkpoint "
                        "(only tensors, dicts, lists, tuples, str, int, float, bool and None load safely)")


# ------------------------------------------------------------------ reading

def load_checkpoint_file(path) -> dict:
    """The checkpoint dict of a file, read with ``weights_only=True`` (no code from the
    file runs) onto the CPU. Raises a one-line :class:`TLNetError` naming the file when it
    is missing, unreadable, truncated or corrupt, holds pickled objects other than
    tensors and plain values, is not a tlnet checkpoint, or lacks :data:`REQUIRED_KEYS`.
    """
    path = Path(path)
    if not path.is_file():
        raise TLNetError("checkpoint not found" if not path.exists() else "checkpoint is not a file", path)
    try:
        with warnings.catch_warnings():
            # torch warns (on stderr) about unusual pickle protocols before refusing the file
            warnings.simplefilter("ignore", UserWarning)
            state = torch.load(path, map_location="cpu", weights_only=True)
    except OSError as exc:
        raise TLNetError(f"cannot read the checkpoint ({exc.strerror or type(exc).__name__})", path) from None
    except Exception as exc:  # torch raises many types for corrupt files  # noqa: BLE001
        refused = _refused_globals(path)
        if refused:
            shown = ", ".join(refused[:_SHOWN]) + (", ..." if len(refused) > _SHOWN else "")
            raise TLNetError(f"refused: the file holds pickled Python objects ({shown}), not only tensors and plain "
                             "values; tlnet never runs code from a checkpoint, so it cannot be loaded", path) from None
        raise TLNetError(f"not a readable checkpoint: the file is truncated, corrupt or not written by torch.save "
                         f"({type(exc).__name__})", path) from None
    if not isinstance(state, dict) or "format" not in state:
        raise TLNetError("not a tlnet checkpoint (no format tag)", path)
    fmt = state["format"]
    if fmt not in FORMATS:
        if isinstance(fmt, str) and fmt.startswith("tlnet-checkpoint-"):
            raise TLNetError(f"checkpoint format {fmt!r} is not one this version of tlnet reads "
                             f"({', '.join(FORMATS)}); "
                             "it was written by another version", path)
        raise TLNetError(f"not a tlnet checkpoint (format {fmt!r})", path)
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise TLNetError(f"incomplete checkpoint: no {', '.join(missing)}", path)
    if not isinstance(state["iteration"], int) or isinstance(state["iteration"], bool):
        raise TLNetError(f"incomplete checkpoint: iteration is a {type(state['iteration']).__name__}, not a number",
                         path)
    weights = state["model"]
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise TLNetError("incomplete checkpoint: 'model' is not a state dict of tensors", path)
    return state


def _refused_globals(path: Path) -> list:
    """Globals the pickle inside a torch zip file names beyond torch's allow-list. Read
    from the pickle's opcodes, nothing is executed; [] for files that are not torch zips."""
    try:
        if not zipfile.is_zipfile(path):
            return []
        return list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    except Exception:  # noqa: BLE001 (a corrupt zip: reported as unreadable)
        return []


def checkpoint_config(state: dict, path) -> Config:
    """The :class:`Config` a checkpoint was trained with (via
    :func:`tlnet.config.config_from_dict`); problems name the checkpoint file."""
    d = state.get("config")
    if isinstance(d, str):  # a JSON text is accepted too (Config.to_json)
        try:
            d = json.loads(d)
        except ValueError:
            raise TLNetError("the configuration stored in the checkpoint is not valid JSON", path) from None
    if not isinstance(d, dict) or not all(isinstance(d.get(s, {}), dict) for s in ("model", "train")):
        raise TLNetError("the configuration stored in the checkpoint is not a dict of model and train settings",
                         path)
    try:
        return config_from_dict(d)
    except TLNetError as exc:
        if exc.path is None:
            raise TLNetError(exc.problem, path) from None
        raise
    except (TypeError, ValueError, AttributeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise TLNetError(f"the configuration stored in the checkpoint is malformed ({first})", path) from None


def describe(state: dict) -> str:
    """"preset 'cpu', stereo": what a checkpoint's config says it was made with."""
    d = state.get("config")
    if isinstance(d, str):
        try:
            d = json.loads(d)
        except ValueError:
            d = {}
    d = d if isinstance(d, dict) else {}
    model = d.get("model") if isinstance(d.get("model"), dict) else {}
    return f"preset {d.get('preset', 'unknown')!r}, {model.get('mode', state.get('mode', 'unknown mode'))}"


def load_weights(model, state: dict, path, cfg: Config | None = None) -> None:
    """Load a checkpoint's weights into ``model`` (strict), or raise one line naming the
    file, what the checkpoint was made with (and ``cfg``, the model's config, where it
    says otherwise) and the first few missing, unexpected and mis-shaped keys.

    BatchNorm running statistics saved by versions that tracked them are dropped first:
    the model no longer has them (normalisation uses batch statistics).
    """
    weights = compatible_state(model, state["model"])
    own = model.state_dict()
    # the weights' own projection mapping: a file of format 1 was trained half a pixel off
    model.pixel_centres = FORMATS.get(state.get("format"), True)
    missing = [k for k in own if k not in weights]
    unexpected = [k for k in weights if k not in own]
    shapes = [(k, tuple(weights[k].shape), tuple(v.shape)) for k, v in own.items()
              if k in weights and tuple(weights[k].shape) != tuple(v.shape)]
    problems = []
    if shapes:
        k, a, b = shapes[0]
        problems.append(f"{len(shapes)} shape mismatch{'es' if len(shapes) > 1 else ''}, first: {k} {a} in the file "
                        f"vs {b} in the model")
    for name, keys in (("missing key", missing), ("unexpected key", unexpected)):
        if keys:
            shown = ", ".join(keys[:_SHOWN]) + (", ..." if len(keys) > _SHOWN else "")
            problems.append(f"{len(keys)} {name}{'s' if len(keys) > 1 else ''}: {shown}")
    if not problems:
        try:
            model.load_state_dict(weights)
            return
        except RuntimeError as exc:  # e.g. a dtype torch cannot copy
            problems.append(str(exc).strip().splitlines()[-1].strip())
    made = f"checkpoint {describe(state)}"
    if cfg is not None:
        asked = f"preset {cfg.preset!r}, {cfg.model.mode}"
        if asked != describe(state):
            made += f"; this model {asked}"
    raise TLNetError(f"weights do not fit this model ({made}; {'; '.join(problems)})", path)


def compatible_state(model, weights: dict) -> dict:
    """``weights`` without the BatchNorm running statistics the model does not have."""
    own = model.state_dict()
    return {k: v for k, v in weights.items() if k in own or not k.endswith(_STALE_BATCHNORM)}


def build_model(state: dict, path, cfg: Config | None = None):
    """A :class:`tlnet.model.detector.TLNet` built from ``cfg`` (default: the checkpoint's
    own config) holding the checkpoint's weights; one-line errors as :func:`load_weights`."""
    from .model.detector import TLNet

    cfg = checkpoint_config(state, path) if cfg is None else cfg
    model = TLNet(cfg.model)
    load_weights(model, state, path, cfg)
    return model


def init_weights(model, state: dict, path) -> dict:
    """Start ``model`` from another checkpoint's weights: every tensor whose name and shape
    match is copied in, the others keep the model's own initialisation (a mono checkpoint
    fills all of a reweighting or add TLNet's tensors: its fusion has no parameters).
    Returns what was taken, for the run's provenance: {"checkpoint", "copied", "of", "from"}.
    A file that fits no tensor of the model is refused (one line): it is another network."""
    weights = compatible_state(model, state.get("model") or {})
    own = model.state_dict()
    fits = {k: v for k, v in weights.items()
            if k in own and isinstance(v, torch.Tensor) and tuple(v.shape) == tuple(own[k].shape)}
    if not fits:
        raise TLNetError(f"--init: no tensor of this checkpoint ({describe(state)}) fits the model being trained "
                         "(no name and shape in common)", path)
    with torch.no_grad():
        for k, v in fits.items():
            own[k].copy_(v.to(own[k].dtype))
    return {"checkpoint": str(path), "copied": len(fits), "of": len(own), "from": describe(state)}


def check_resumable(state: dict, path) -> None:
    """Refuse (one line) a checkpoint that lacks the optimizer and RNG state --resume needs."""
    missing = [k for k in RESUME_KEYS if k not in state]
    if missing:
        raise TLNetError(f"cannot resume from this checkpoint: it has no {', '.join(missing)} (it still serves "
                         "tlnet infer and detect)", path)
    rng = state.get("torch_rng")
    if not isinstance(state.get("optimizer"), dict) or not (isinstance(rng, torch.Tensor) and rng.dtype == torch.uint8):
        raise TLNetError("cannot resume from this checkpoint: its optimizer or random-number state is malformed", path)


__all__ = ["FORMAT", "FORMATS", "resolve_device", "save_checkpoint", "load_checkpoint_file", "checkpoint_config",
           "load_weights", "init_weights", "build_model", "compatible_state", "check_resumable", "describe"]
