import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parents[1]


def test_search_runs_and_writes_result(prepared, tmp_path):
    from plyfollow_train.cli import main
    out = tmp_path / "search.json"
    assert main(["search", "--prepared", str(prepared), "--split", str(prepared / "split.csv"),
                 "--trials", "3", "--epochs", "2", "--batches", "16,32", "--limit-batches", "2",
                 "--startup-trials", "1", "--warmup-epochs", "0", "--threads", "1", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert len(r["trials"]) == 3 and r["best"] is not None
    assert 1e-5 <= r["best"]["lr"] <= 1e-2 and r["best"]["batch"] in (16, 32)


@pytest.mark.skipif(os.environ.get("PLYFOLLOW_SKIP_TORCHRUN") == "1", reason="PLYFOLLOW_SKIP_TORCHRUN=1")
def test_torchrun_two_cpu_processes(prepared, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(HERE)}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
                        "--standalone",
                        "-m", "plyfollow_train", "train", "--prepared", str(prepared),
                        "--split", str(prepared / "split.csv"), "--out", str(out), "--members", "1",
                        "--epochs", "2", "--batch", "16", "--threads", "1", "--device", "cpu"],
                       cwd=HERE, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "(2 × 8)" in r.stdout  # the batch was split over the two processes
    card = tomllib.loads((out / "model.toml").read_text())
    assert card["test_errors"]["training"]["processes"] == 2
    assert r.stdout.count("model.toml: written") == 1  # rank 0 alone writes
