"""The command-line arguments the benchmark scripts share (a module, not a script).

A script builds its parser here and adds its own arguments on top::

    import common  # benchmarks/ is on sys.path when a script runs

    ap = common.parser(__doc__)
    common.add_data(ap)
    common.add_split(ap, "val")
    common.add_frames(ap, 20)
    ap.add_argument("--repeat", type=int, default=3)

Standard library and tlnet only (benchmarks/gpu_check.py may import it on a bare GPU machine).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def parser(doc: str | None) -> argparse.ArgumentParser:
    """An ArgumentParser whose ``--help`` prints the script's docstring as written."""
    return argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)


def comma_list(kind=str):
    """An argparse ``type``: "a,b,c" -> [kind(a), kind(b), kind(c)] (empty items dropped)."""
    def parse(text: str) -> list:
        try:
            return [kind(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of {kind.__name__}") from None
    parse.__name__ = f"list of {kind.__name__}"
    return parse


def add_data(ap, required: bool = True, help: str = "dataset root (KITTI layout: training/, ImageSets/)"):
    ap.add_argument("--data", required=required, help=help)


def add_split(ap, default: str = "val", help: str | None = None):
    ap.add_argument("--split", default=default, help=help or f"split of --data (default {default})")


def add_frames(ap, default, help: str | None = None):
    ap.add_argument("--frames", type=int, default=default,
                    help=help or f"the first N frames of the split (default {default})")


def add_threads(ap, help: str = "torch CPU threads (default 0: torch's default, all cores)"):
    ap.add_argument("--threads", type=int, default=0, help=help)


def add_checkpoint(ap, required: bool = False):
    ap.add_argument("--checkpoint", required=required, help="a training checkpoint (RUN/final.pt)")


def add_preset(ap, default: str = "cpu"):
    ap.add_argument("--preset", default=default, help=f"config preset (default {default})")


def add_mode(ap, default: str = "stereo"):
    ap.add_argument("--mode", default=default, choices=("mono", "stereo"), help=f"default {default}")


def add_modes(ap, default: str | None = "stereo"):
    """``--modes mono,stereo`` (a list), ``--mode`` its hidden alias."""
    kind = comma_list()
    ap.add_argument("--modes", type=kind, default=None if default is None else kind(default),
                    help="comma-separated: mono,stereo" + (f" (default {default})" if default else ""))
    ap.add_argument("--mode", dest="modes", type=kind, help=argparse.SUPPRESS)


def add_sets(ap, help: str = "a config override section.key=value (repeatable), e.g. model.align.range=3",
             dest: str = "overrides"):
    ap.add_argument("--set", dest=dest, action="append", default=[], metavar="KEY=VALUE", help=help)


def add_json(ap, help: str = "also write the figures as JSON to this file"):
    ap.add_argument("--json", default=None, metavar="PATH", help=help)


def add_classes(ap, default: str = "Car", help: str | None = None):
    ap.add_argument("--classes", type=comma_list(), default=comma_list()(default),
                    help=help or f"comma-separated classes (default {default})")


def set_args(items) -> list:
    """``--set`` items as command-line words for a ``tlnet`` subprocess."""
    return [word for item in items for word in ("--set", item)]


def tlnet_command() -> list:
    """The ``tlnet`` CLI of this interpreter (its console script, else ``python -m tlnet``), as
    the words of a subprocess command."""
    exe = Path(sys.executable).with_name("tlnet")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "tlnet"]
