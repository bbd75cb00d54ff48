"""Wall time of whole ``tlnet train`` processes: this tree against another checkout, one run.

Usage:
    git worktree add ../tlnet-base c2a14c8          # the version to compare against
    python benchmarks/train_wall.py --data data/synth2k --base-src ../tlnet-base/src \\
        [--modes stereo,mono] [--set train.stage_iters=100,200,680,100] [--set ...]

For each mode, the same command (``tlnet train --preset cpu --mode M --no-progress`` plus
the ``--set`` items, same data, split and seed) runs once with ``PYTHONPATH`` pointing at
``--base-src`` and once at this tree's ``src/``, one after the other on an otherwise idle
machine, each from process start to exit (imports, dataset checks, PNG decoding, the
schedule, the final checkpoint). ``--set`` keys the base version does not know are
refused by it, so give only keys both understand. Prints seconds and the speed-up.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1] / "src"
LAUNCH = "import sys; from tlnet.cli import main; sys.exit(main())"


def timed_train(src: Path, data: str, mode: str, sets: list, out: Path) -> float:
    cmd = [sys.executable, "-c", LAUNCH, "train", "--data", data, "--split", "train", "--mode", mode,
           "--preset", "cpu", "--out", str(out), "--no-progress"] + sum((["--set", s] for s in sets), [])
    env = dict(os.environ, PYTHONPATH=str(src))
    t = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--base-src", required=True, help="the src/ folder of the version to compare against")
    ap.add_argument("--modes", default="stereo,mono")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    args = ap.parse_args()
    data = str(Path(args.data).resolve())
    base = Path(args.base_src).resolve()
    print(f"| mode | {base} (s) | this tree (s) | speed-up |\n|---|---|---|---|", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes.split(","):
            secs = []
            for k, src in enumerate((base, HERE)):
                out = Path(tmp) / f"{mode}{k}"
                secs.append(timed_train(src, data, mode, args.sets, out))
                shutil.rmtree(out)
            print(f"| {mode} | {secs[0]:.0f} | {secs[1]:.0f} | {secs[0] / secs[1]:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
