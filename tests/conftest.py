import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
KITTI_SAMPLES = Path(os.environ.get("TLNET_KITTI_SAMPLES", REPO.parent / "shared" / "data" / "kitti_samples"))

# A KITTI-like camera pair used by hand-computed tests (values of KITTI frame 000107).
F = 721.5377
P2_KITTI = np.array([[F, 0.0, 609.5593, 44.85728], [0.0, F, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])
P3_KITTI = np.array([[F, 0.0, 609.5593, -339.5242], [0.0, F, 172.854, 2.199936], [0.0, 0.0, 1.0, 0.002729905]])


@pytest.fixture
def kitti_samples():
    if not (KITTI_SAMPLES / "training").is_dir():
        pytest.skip(f"real KITTI sample frames not found at {KITTI_SAMPLES}")
    return KITTI_SAMPLES
