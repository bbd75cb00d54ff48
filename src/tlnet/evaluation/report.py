"""Markdown tables of evaluated runs, built from run folders so that no figure is typed by
hand: the paper's three Car tables, mean +- std over seeds, every class at KITTI's
thresholds, and the provenance of each row (commit, threads, device, precision, command).

A run folder holds ``eval.json`` (``tlnet eval --json``), ``provenance.json`` and
``config.json`` (``tlnet train``); ``tlnet report RUN ...`` and
``benchmarks/experiments.py`` print these tables.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ..errors import TLNetError

# the paper's Tables 1-3: (metric, thresholds, name, unit)
PAPER_TABLES = (("3d", ("0.3", "0.5", "0.7"), "AP_3D", "IoU"), ("bev", ("0.3", "0.5", "0.7"), "AP_BEV", "IoU"),
                ("loc", ("2.0", "1.0", "0.5"), "AP_LOC", "m"))
SUMMARY = (("3d", "0.5", "AP_3D@0.5"), ("3d", "0.3", "AP_3D@0.3"), ("bev", "0.5", "AP_BEV@0.5"),
           ("loc", "1.0", "AP_LOC@1m"))
KITTI_IOU = {"Car": "0.7", "Pedestrian": "0.5", "Cyclist": "0.5"}


def paper_tables(results: dict, key: str = "R11") -> str:
    """Markdown tables in the layout of the paper's Tables 1-3 (Car; rows = runs)."""
    results = {k: r for k, r in results.items() if _has(r, "Car", PAPER_TABLES)}
    if not results:
        return "(no run has Car results at the paper's thresholds)"
    out = []
    for metric, thresholds, name, unit in PAPER_TABLES:
        head = "| method | " + " | ".join(f"{name} {unit}={t} (E / M / H)" for t in thresholds) + " |"
        lines = [head, "|---|" + "---|" * len(thresholds)]
        for method, res in results.items():
            cells = []
            for t in thresholds:
                v = res["Car"][metric][t][key]
                cells.append(f"{v['easy']:.2f} / {v['moderate']:.2f} / {v['hard']:.2f}")
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        out.append("\n".join(lines))
    return "\n\n".join(out)


def r40_line(results: dict) -> str:
    """Each run's moderate Car AP_3D@0.5 in R40, on one line ('AP_3D@0.5 moderate, R40: mono
    2.17, stereo 0.79'). R11's first recall point counts 1/11 (9.09) whenever the best-scored
    box is right, so a weak model's R11 can read 9-10 where its R40 is 1-2."""
    cells = [f"{method} {res['Car']['3d']['0.5']['R40']['moderate']:.2f}" for method, res in results.items()
             if _has(res, "Car", (("3d", ("0.5",)),))]
    return "AP_3D@0.5 moderate, R40: " + (", ".join(cells) if cells else "(no run has Car AP_3D@0.5)")


def _has(res: dict, cls: str, tables) -> bool:
    """Whether an eval dict holds ``cls`` at every (metric, thresholds) of ``tables``
    (``tlnet eval --classes`` or custom thresholds can leave them out)."""
    entry = res.get(cls)
    return isinstance(entry, dict) and all(t in entry.get(m, {}) for m, ts, *_ in tables for t in ts)


def seed_groups(names) -> dict:
    """{row: [seed, ...]} of names of the form ROW_sSEED (runs without the suffix are skipped)."""
    groups = {}
    for name in names:
        m = re.fullmatch(r"(.+)_s(\d+)", name)
        if m:
            groups.setdefault(m.group(1), []).append(int(m.group(2)))
    return groups


def seed_summary(results: dict, rows: list, seeds: list, key: str = "R11") -> str:
    """Markdown: per row, moderate Car AP of each seed and mean +- std (population) over seeds."""
    head = "| row | seeds | " + " | ".join(f"{label} mod: per seed; mean +- std" for _, _, label in SUMMARY) + " |"
    lines = [head, "|---|---|" + "---|" * len(SUMMARY)]
    need = [(m, (t,)) for m, t, _ in SUMMARY]
    for name in rows:
        have = [s for s in seeds if f"{name}_s{s}" in results and _has(results[f"{name}_s{s}"], "Car", need)]
        if not have:
            continue
        cells = []
        for metric, t, _ in SUMMARY:
            v = np.array([results[f"{name}_s{s}"]["Car"][metric][t][key]["moderate"] for s in have])
            cells.append(" / ".join(f"{x:.2f}" for x in v) + f"; {v.mean():.2f} +- {v.std():.2f}")
        lines.append(f"| {name} | {','.join(map(str, have))} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def class_table(results: dict) -> str:
    """Markdown: per row and class, moderate AP_3D and AP_BEV (R11 and R40) at KITTI's
    threshold of the class (Car 0.7, Pedestrian and Cyclist 0.5), plus Car at 0.5."""
    lines = ["| row | class | valid GT (moderate) | AP_3D R11 / R40 | AP_BEV R11 / R40 |", "|---|---|---|---|---|"]
    for name, res in results.items():
        for cls in ("Car", "Pedestrian", "Cyclist"):
            if cls not in res:
                continue
            n = res.get("meta", {}).get("classes", {}).get(cls, {}).get("ground_truths", {}).get("moderate", "")
            for t in ([KITTI_IOU[cls], "0.5"] if cls == "Car" else [KITTI_IOU[cls]]):
                if not _has(res, cls, [("3d", (t,)), ("bev", (t,))]):
                    continue
                cells = [f"{res[cls][m][t]['R11']['moderate']:.2f} / {res[cls][m][t]['R40']['moderate']:.2f}"
                         for m in ("3d", "bev")]
                lines.append(f"| {name} | {cls} @ {t} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _short(commit, dirty) -> str:
    if not commit:
        return "unknown"
    return commit[:10] + (" + uncommitted changes" if dirty else "")


def provenance_table(runs: dict) -> str:
    """Markdown: what produced each row: {name: (provenance entries of its training, the
    evaluation's meta)}."""
    lines = ["| row | commit | torch | threads | device | precision | processes | iterations | train wall (min) | "
             "command |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, (entries, _meta) in runs.items():
        if not entries:
            lines.append(f"| {name} | no provenance.json in the run folder | | | | | | | | |")
            continue
        for k, e in enumerate(entries):
            label = name if k == 0 else f"{name} (resumed)"
            lines.append(
                f"| {label} | {_short(e.get('commit'), e.get('dirty'))} | {e.get('torch')} | {e.get('threads')} | "
                f"{e.get('device')} | {e.get('precision')} | {e.get('world_size', 1)} | "
                f"{e.get('iterations_from')}-{e.get('iterations_to')} | {e.get('wall_s', 0) / 60:.1f} | "
                f"`{e.get('command', '')}` |")
    return "\n".join(lines)


def _inference_entries(results_dir: Path) -> list:
    """The training provenance of the checkpoint a result folder's inference.json names, each
    entry's command followed by the inference settings that differ (e.g. ``--set
    model.stereo_align=true``); [] when there is none."""
    from ..provenance import read_run

    inference = results_dir / "inference.json"
    found = read_run(results_dir) if inference.is_file() else None
    if not found:
        return []
    try:
        overrides = json.loads(inference.read_text(encoding="utf-8")).get("overrides", [])
    except (OSError, ValueError):
        overrides = []
    extra = " ".join(f"--set {o}" for o in overrides)
    entries = [dict(e) for e in found["runs"]]
    for e in entries:
        e["command"] = f"{e.get('command', '')}; infer {extra}" if extra else e.get("command", "")
    return entries


def load_runs(run_dirs) -> tuple:
    """({name: eval dict}, {name: (provenance entries, eval meta)}) of run folders; the
    name is the folder's name. A folder without eval.json raises a one-line TLNetError."""
    results, prov = {}, {}
    for run in map(Path, run_dirs):
        ev = run / "eval.json"
        if not ev.is_file():
            raise TLNetError("no eval.json (run tlnet eval --json RUN/eval.json on its results first)", run)
        try:
            results[run.name] = json.loads(ev.read_text(encoding="utf-8"))
        except ValueError as exc:
            raise TLNetError(f"eval.json does not parse ({exc.msg})", ev) from None
        entries = []
        if (run / "provenance.json").is_file():
            try:
                entries = json.loads((run / "provenance.json").read_text(encoding="utf-8")).get("runs", [])
            except ValueError:
                entries = []
        else:  # a row evaluated from another run's checkpoint (RUN/results/inference.json names it)
            entries = _inference_entries(run / "results")
        prov[run.name] = (entries, results[run.name].get("meta", {}))
    return results, prov


def build_report(run_dirs, key: str = "R11") -> str:
    """The whole Markdown report of run folders (tables, then what produced them)."""
    results, prov = load_runs(run_dirs)
    parts = [f"Car, moderate and all difficulties, {key} (easy / moderate / hard)", paper_tables(results, key)]
    groups = seed_groups(results)
    if any(len(s) > 1 for s in groups.values()):
        seeds = sorted({s for v in groups.values() for s in v})
        parts += ["Mean +- std over seeds (population std)", seed_summary(results, list(groups), seeds, key)]
    if any(set(r) & {"Pedestrian", "Cyclist"} for r in results.values()):
        parts += ["Every class, moderate, at KITTI's thresholds", class_table(results)]
    parts += ["What produced each row (RUN/provenance.json)", provenance_table(prov)]
    return "\n\n".join(parts)
