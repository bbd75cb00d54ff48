"""ONNX export of the detector's networks, and onnxruntime in their place at inference.

``export_onnx(checkpoint, out_dir)`` writes three graphs at the checkpoint's input size and
a JSON of what the package needs around them (``export.json``):

* ``backbone.onnx``: images (V, 3, H, W) of one frame (V = 1 mono, 2 stereo: left, right),
  mean-subtracted at the input size -> ``objectness`` (1, 2, H/32, W/32) logits of the left
  image, ``rpn_map`` (V, C_rpn, H, W) (the 1x1 bottleneck the RPN crops), ``features``
  (V, C, H, W) (the pyramid map the refinement crops). BatchNorm keeps the model's
  per-frame batch statistics (it exports as mean/variance reductions over the frame's
  images).
* ``rpn.onnx``: the RoIAlign crops of R anchors (R dynamic), ``left`` (R, C_rpn, s, s)
  and in stereo ``right`` -> ``logits`` (R, 2), ``deltas`` (R, 6). The coherence
  reweighting (or the add / concat ablation) is inside the graph.
* ``refine.onnx``: the crops of K proposals, ``left`` [, ``right``] [, ``left_context``,
  ``right_context`` under ``model.refine_context``] [, ``geometry`` (K, 6) under
  ``model.refine_geometry``] -> ``cls`` (K, C + 1), ``box`` (K, 6C), ``ori`` (K, 2C).

What stays in the package's code, and so still needs torch and torchvision: the anchors
and their projection, RoIAlign (torchvision's kernel, so that both runtimes crop the same
maps identically), decoding, NMS and the stereo depth alignment. :class:`OnnxTLNet` is the
detector with its networks replaced by onnxruntime sessions: everything else is
:class:`tlnet.model.detector.TLNet`'s own code, so the inference-only ``--set`` settings
apply as they do with torch.

The graphs run in float32. ``export.json`` carries its own format version
(:data:`EXPORT_FORMAT`), the checkpoint's format (its projection mapping), the whole
config, the input size, the normalisation and the anchor sizes, and the SHA-256 of each
graph: a folder whose graphs come from another export is refused.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .checkpoint import FORMATS, build_model, checkpoint_config, load_checkpoint_file
from .config import apply_inference_overrides, class_sizes, config_from_dict
from .errors import TLNetError
from .model.detector import TLNet
from .model.roialign import prepare

EXPORT_FORMAT = "tlnet-onnx-1"
META = "export.json"
GRAPHS = ("backbone", "rpn", "refine")
OPSET = 18
_EXAMPLE_ROIS = 5  # the traced number of RoIs; the graphs take any number


def _crop_names(cfg, stage: str) -> list:
    names = ["left", "right"] if cfg.mode == "stereo" else ["left"]
    if stage == "refine" and cfg.refine_context:
        names += [f"{n}_context" for n in names]
    return names


def graph_inputs(cfg) -> dict:
    """Each graph's input names and shapes for a :class:`~tlnet.config.ModelConfig`
    (``"R"`` marks the dynamic number of RoIs)."""
    views = 2 if cfg.mode == "stereo" else 1
    pool = cfg.coherence_pool if cfg.mode == "stereo" else (1, 1)
    rpn_s, ref_s = cfg.rpn_roi_size * pool[0], cfg.refine_roi_size * pool[1]
    out = {"backbone": {"images": [views, 3, cfg.image_height, cfg.image_width]},
           "rpn": {n: ["R", cfg.rpn_channels, rpn_s, rpn_s] for n in _crop_names(cfg, "rpn")},
           "refine": {n: ["R", cfg.pyramid_channels, ref_s, ref_s] for n in _crop_names(cfg, "refine")}}
    if cfg.refine_geometry:
        from .model.heads import GEOMETRY_FEATURES

        out["refine"]["geometry"] = ["R", GEOMETRY_FEATURES]
    return out


GRAPH_OUTPUTS = {"backbone": ["objectness", "rpn_map", "features"], "rpn": ["logits", "deltas"],
                 "refine": ["cls", "box", "ori"]}


class _Backbone(nn.Module):
    def __init__(self, model: TLNet):
        super().__init__()
        self.model = model

    def forward(self, images):
        m = self.model
        pool5, feat = m.backbone(images)
        return m.objectness(pool5[:1]), m.bottleneck(feat), feat


class _Head(nn.Module):
    """A head on its unfused crops (the fusion inside), as the package crops them."""

    def __init__(self, model: TLNet, stage: str, geometry: bool):
        super().__init__()
        self.model, self.stage, self.geometry = model, stage, geometry

    def forward(self, *inputs):
        crops = list(inputs[:-1] if self.geometry else inputs)
        x = self.model.fuse_head_crops(crops, self.stage)
        if self.stage == "rpn":
            return self.model.rpn(x)
        return self.model.refine(x, inputs[-1] if self.geometry else None)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def export_onnx(checkpoint, out_dir, force: bool = False, opset: int = OPSET) -> dict:
    """Write the three graphs and ``export.json`` of a checkpoint into ``out_dir``; returns
    the JSON's contents. Everything is written into a temporary folder beside ``out_dir``
    first and moved into place at the end: a failed export leaves nothing half-written, and
    an existing export is replaced only with ``force``."""
    out = Path(out_dir).resolve()
    if out.exists() and not out.is_dir():
        raise TLNetError("--out is a file, not a folder", out)
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise TLNetError("is not empty; pass --force to replace the export in it or choose another --out", out)
        foreign = sorted(p.name for p in out.iterdir() if p.name not in (META, *(f"{g}.onnx" for g in GRAPHS)))
        if foreign:  # --force replaces an export, never a folder of other files (a run folder, say)
            raise TLNetError(f"holds files that are not an export's (e.g. {foreign[0]}); --force replaces only an "
                             "export: choose another --out", out)
    try:
        import onnx  # noqa: F401  (the exporter's dependency)
    except ImportError:
        raise TLNetError("ONNX export needs the onnx package: pip install -e '.[onnx]'") from None
    state = load_checkpoint_file(checkpoint)
    cfg = checkpoint_config(state, checkpoint)
    model = build_model(state, checkpoint, cfg).eval()
    m = model.cfg
    shapes = graph_inputs(m)
    example = {g: {n: torch.randn(*[_EXAMPLE_ROIS if d == "R" else d for d in s]) for n, s in ins.items()}
               for g, ins in shapes.items()}
    example["backbone"]["images"] *= 50.0  # the scale of mean-subtracted pixels
    modules = {"backbone": _Backbone(model), "rpn": _Head(model, "rpn", False),
               "refine": _Head(model, "refine", bool(m.refine_geometry))}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp's folder is private; the export is a normal folder
    try:
        meta_graphs = {}
        for name in GRAPHS:
            args = tuple(example[name].values())
            rois = torch.export.Dim("rois", min=1, max=1 << 20)
            # the heads take *inputs: one entry for the whole tuple
            dynamic = None if name == "backbone" else (tuple({0: rois} for _ in args),)
            path = tmp / f"{name}.onnx"
            with warnings.catch_warnings(), torch.no_grad():
                warnings.simplefilter("ignore")
                torch.onnx.export(modules[name], args, str(path), input_names=list(example[name]),
                                  output_names=GRAPH_OUTPUTS[name], opset_version=opset, dynamic_shapes=dynamic,
                                  dynamo=True, external_data=False, verbose=False, report=False)
            meta_graphs[name] = {"file": path.name, "sha256": _sha256(path), "inputs": shapes[name],
                                 "outputs": GRAPH_OUTPUTS[name]}
        meta = {"format": EXPORT_FORMAT, "checkpoint": os.fspath(Path(checkpoint).resolve()),
                "checkpoint_format": state["format"], "iteration": state["iteration"], "mode": m.mode,
                "input_size": [m.image_width, m.image_height], "pixel_mean": list(m.pixel_mean),
                "classes": list(m.classes),
                "anchor_sizes": {c: list(map(float, s)) for c, s in zip(m.classes, class_sizes(m))},
                "opset": opset, "torch": torch.__version__, "graphs": meta_graphs, "config": cfg.to_dict()}
        (tmp / META).write_text(json.dumps(meta, indent=2) + "\n")
        if out.exists():
            old = out.with_name(f".{out.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out, old)
            try:
                os.replace(tmp, out)
            except OSError:
                os.replace(old, out)  # the previous export back in place
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return meta


# ------------------------------------------------------------------ onnxruntime in torch's place

def read_export(model_dir) -> tuple:
    """(export.json's dict, the Config it holds) of an export folder, checked: its format
    version, every graph present with the recorded SHA-256, and graph inputs of the shapes
    the config implies. Problems raise one line naming the file."""
    root = Path(model_dir)
    meta_path = root / META
    if not root.is_dir():
        raise TLNetError("not an export folder (run tlnet export first)" if not root.exists()
                         else "--model is a file, not an export folder", root)
    if not meta_path.is_file():
        raise TLNetError(f"no {META}: not a tlnet ONNX export", root)
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise TLNetError(f"unreadable export description ({type(exc).__name__})", meta_path) from None
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT:
        fmt = meta.get("format") if isinstance(meta, dict) else None
        raise TLNetError(f"export format {fmt!r} is not the one this version of tlnet reads ({EXPORT_FORMAT}); "
                         "export the checkpoint again", meta_path)
    try:
        cfg = config_from_dict(meta["config"])
    except (KeyError, TypeError, ValueError, TLNetError) as exc:
        raise TLNetError(f"malformed config in the export description ({exc})", meta_path) from None
    m = cfg.model
    if list(meta.get("input_size", [])) != [m.image_width, m.image_height]:
        raise TLNetError(f"input size {meta.get('input_size')} does not match its config's "
                         f"{m.image_width}x{m.image_height}", meta_path)
    if meta.get("checkpoint_format") not in FORMATS:
        raise TLNetError(f"unknown checkpoint format {meta.get('checkpoint_format')!r}", meta_path)
    expected = graph_inputs(m)
    graphs = meta.get("graphs") if isinstance(meta.get("graphs"), dict) else {}
    for name in GRAPHS:
        g = graphs.get(name)
        if not isinstance(g, dict):
            raise TLNetError(f"no {name} graph described", meta_path)
        path = root / f"{name}.onnx"
        if not path.is_file():
            raise TLNetError(f"missing {path.name}", root)
        if g.get("inputs") != expected[name]:
            raise TLNetError(f"the {name} graph's inputs {g.get('inputs')} are not what its config needs "
                             f"({expected[name]})", meta_path)
        if _sha256(path) != g.get("sha256"):
            raise TLNetError(f"is not the graph this export wrote (SHA-256 differs: another model's file?)", path)
    return meta, cfg


def _session(path: Path, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    # no busy-waiting between runs: torch's RoIAlign and NMS share the cores in between
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 (onnxruntime raises its own types for a bad graph)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise TLNetError(f"onnxruntime cannot load this graph ({first[:200]})", path) from None


class OnnxTLNet(TLNet):
    """:class:`TLNet` whose CNN and heads are onnxruntime sessions of an export folder; the
    anchors, projection, RoIAlign, decoding, NMS and alignment are the package's. CPU,
    float32, inference only."""

    def __init__(self, cfg, model_dir, threads: int | None = None):
        super().__init__(cfg, networks=False)
        threads = threads or torch.get_num_threads()
        root = Path(model_dir)
        self.sessions = {name: _session(root / f"{name}.onnx", threads) for name in GRAPHS}
        self.input_names = {name: [i.name for i in s.get_inputs()] for name, s in self.sessions.items()}

    @property
    def device(self):
        return torch.device("cpu")

    def set_precision(self, precision: str = "fp32", channels_last: bool = True, notice: bool = True) -> str:
        if precision != "fp32" and notice:
            print(f"tlnet: the ONNX graphs run in fp32 (train.precision={precision} applies to the torch runtime)",
                  file=sys.stderr)
        self.precision = "fp32"
        return "fp32"

    def _run(self, name: str, arrays) -> list:
        feed = {n: np.ascontiguousarray(a.numpy() if isinstance(a, torch.Tensor) else a, dtype=np.float32)
                for n, a in zip(self.input_names[name], arrays)}
        return [torch.from_numpy(o) for o in self.sessions[name].run(None, feed)]

    def maps(self, frames) -> tuple:
        from .model.inputs import FrameInput

        frames = [frames] if isinstance(frames, FrameInput) else frames
        outs = [self._run("backbone", [f.images]) for f in frames]  # one frame a run: BatchNorm is per frame
        # in the layout RoIAlign reads (as TLNet.maps gives them): one copy a frame, not one a crop call
        return (torch.cat([o[0] for o in outs]), [prepare(o[1]) for o in outs], [prepare(o[2]) for o in outs])

    def roi_features(self, fmap, boxes, inp, stage, rois=None, first: int = 0):
        # the heads' graphs fuse the crops themselves
        return self.head_crops(fmap, boxes, inp, stage, rois, first)

    def run_rpn(self, x, labels) -> tuple:
        return tuple(self._run("rpn", x))

    def rpn_for_proposals(self, x, labels) -> tuple:
        return self.run_rpn(x, labels)  # one graph holds both branches

    def run_refine(self, x, geometry=None) -> tuple:
        return tuple(self._run("refine", list(x) + ([geometry] if geometry is not None else [])))

    def features(self, frames):
        raise TLNetError("an ONNX model runs inference only (no training, no feature maps of its own)")


def load_onnx_model(model_dir, overrides=()) -> tuple:
    """(:class:`OnnxTLNet`, Config) of an export folder, with inference-only ``overrides`` as
    :func:`tlnet.inference.load_model` takes them."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        raise TLNetError("--runtime onnx needs onnxruntime: pip install -e '.[onnx]'") from None
    meta, cfg = read_export(model_dir)
    apply_inference_overrides(cfg, overrides)
    model = OnnxTLNet(cfg.model, model_dir)
    model.pixel_centres = FORMATS[meta["checkpoint_format"]]
    model.eval()
    model.set_precision(cfg.train.precision, notice=any(o.startswith("train.precision") for o in overrides))
    return model, cfg


__all__ = ["EXPORT_FORMAT", "GRAPHS", "OnnxTLNet", "export_onnx", "graph_inputs", "load_onnx_model", "read_export"]
