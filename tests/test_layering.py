"""Import layering: the evaluator and the KITTI label I/O stand without the dataset code.

``tlnet eval`` (and anyone scoring result files) needs only numpy; importing it must not
pull in torch (seconds of start-up, and a heavy dependency) or the dataset module.
Checked in a fresh interpreter, since this test process has long imported everything.
"""

import subprocess
import sys

import pytest

HEAVY = ("torch", "tlnet.data.dataset", "tlnet.model", "tlnet.training", "tlnet.inference", "PIL", "matplotlib")


def _imported_after(code: str) -> list[str]:
    probe = (f"import sys\n{code}\n"
             f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return [m for m in done.stdout.strip().split(",") if m]


@pytest.mark.parametrize("code", [
    "import tlnet.evaluation, tlnet.data.kitti",
    "from tlnet.data.kitti import Objects, read_labels, write_labels, read_calib, read_plane, read_split",
    "from tlnet.evaluation import evaluate, evaluate_folders, format_table, write_json",
    "import tlnet.data, tlnet.geometry",
])
def test_evaluator_and_label_io_import_without_torch_or_the_dataset(code):
    assert _imported_after(code) == []


def test_dataset_names_still_load_from_tlnet_data():
    assert "tlnet.data.dataset" in _imported_after("from tlnet.data import Frame, KittiDataset")
    import tlnet.data
    from tlnet.data.dataset import Frame, KittiDataset

    assert tlnet.data.Frame is Frame and tlnet.data.KittiDataset is KittiDataset
    assert {"Frame", "KittiDataset"} <= set(dir(tlnet.data))
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        tlnet.data.Nope  # noqa: B018
