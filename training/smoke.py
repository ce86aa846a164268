#!/usr/bin/env python3
"""onnxruntime reference outputs for the Rust side's tract check (see plyfollow_train/smoke.py):

    $(training/setup.sh) training/smoke.py --model models/NAME --prepared PREP --rows 16 [--out DIR]

Same as `python -m plyfollow_train smoke …`.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from plyfollow_train.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["smoke", *sys.argv[1:]]))
