import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
torch.set_num_threads(1)

from plyfollow_train.synthetic import make_prepared  # noqa: E402

# A preprocess table shaped like the Rust side's, with a subtable and an array, to check it is
# copied verbatim into the card.
EXTRA_PREPROCESS = """robot_side_px = [16.0, 31.0]

[preprocess.crop]
u0 = 0
v0 = 0
width = 512
height = 512
"""


@pytest.fixture(scope="session")
def prepared(tmp_path_factory) -> Path:
    """32×32, 2 grasps × 40 poses × 2 shots = 160 frames, with split.csv inside."""
    return make_prepared(tmp_path_factory.mktemp("prep") / "prep", 32, 32, poses=40,
                         extra_preprocess=EXTRA_PREPROCESS)


@pytest.fixture(scope="session")
def trained(prepared, tmp_path_factory) -> Path:
    """A 2-member compact model folder from one short epoch of training."""
    from plyfollow_train.cli import main
    out = tmp_path_factory.mktemp("model") / "compact"
    rc = main(["train", "--prepared", str(prepared), "--split", str(prepared / "split.csv"),
               "--arch", "compact", "--out", str(out), "--members", "2", "--epochs", "1",
               "--batch", "16", "--threads", "1", "--seed", "3"])
    assert rc == 0
    return out
