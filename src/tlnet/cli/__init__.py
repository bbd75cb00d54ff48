"""The ``tlnet`` command.

Each module in this package that defines ``register(subparsers)`` adds one
subcommand; ``register`` creates its parser and sets ``func`` (called with the parsed
arguments, returns an exit code or None). Bad input surfaces as
:class:`tlnet.errors.TLNetError` and is printed as one line with exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from .. import __version__
from ..errors import TLNetError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tlnet",
        description="TLNet: LiDAR-free stereo 3D object detection (Qin et al., CVPR 2019) on KITTI-format data.",
    )
    parser.add_argument("--version", action="version", version=f"tlnet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{__name__}.{info.name}")
        if hasattr(module, "register"):
            module.register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        code = args.func(args)
    except TLNetError as exc:
        print(f"tlnet {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a write that failed: permission, a full disk, a folder where a file belongs
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"tlnet {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tlnet {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(code or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
