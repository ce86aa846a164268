import tomllib

import numpy as np
import pytest
import torch

from plyfollow_train.data import Prepared
from plyfollow_train.export import (CARD_KEYS, TRACT_OPS, ExportError, check_graph, export_onnx,
                                    ort_session, verify)
from plyfollow_train.models import build


@pytest.mark.parametrize("arch", ["compact", "compact-patch4", "compact-patch4-24"])
def test_compact_any_size_and_tract_ops(tmp_path, arch):
    for hw in [(32, 32), (48, 64)]:
        m, _ = build(arch, hw)
        m.set_depth_stats(0.6, 0.1)
        m.eval()
        p = tmp_path / f"c{hw[0]}x{hw[1]}.onnx"
        export_onnx(m, p, hw)
        ops = check_graph(p, hw, strict_ops=True)
        assert set(ops) <= TRACT_OPS
        x = np.random.default_rng(0).uniform(0.3, 1.5, (3, 1, *hw)).astype(np.float32)
        x[:, :, :5] = 0
        assert verify(p, m, x) < 1e-5


def test_patch_stems_go_straight_to_a_quarter():
    """The patch stems replace compact's 48² and 24² stages: 96² in, 32 × 24² after the stem
    (and after `-24`'s extra conv), compact's 48 × 12² stage next."""
    x = torch.zeros(1, 2, 96, 96)
    for arch, stem_layers in [("compact-patch4", 3), ("compact-patch4-24", 6)]:
        m, _ = build(arch, (96, 96))
        f = m.backbone.features.eval()
        first = f[0]
        assert (first.kernel_size, first.stride, first.padding) == ((4, 4), (4, 4), (0, 0))
        assert f[:stem_layers](x).shape == (1, 32, 24, 24)
        assert f[:stem_layers + 3](x).shape == (1, 48, 12, 12)
        assert m(torch.zeros(1, 1, 96, 96)).shape == (1, 5)


def test_verify_fails_when_graph_and_model_differ(tmp_path):
    m, _ = build("compact", (32, 32))
    m.eval()
    p = tmp_path / "c.onnx"
    export_onnx(m, p, (32, 32))
    with torch.no_grad():
        m.backbone.head[-1].bias += 0.01
    with pytest.raises(ExportError, match="differ by"):
        verify(p, m, np.full((1, 1, 32, 32), 0.6, np.float32))


def test_missing_imagenet_weights_warn_loudly(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    m, info = build("resnet18", (64, 64), pretrained="auto")
    err = capsys.readouterr().err
    assert "WARNING" in err and "RANDOM" in err and "resnet18-f37072fd.pth" in err
    assert info["init"].startswith("random")
    assert m.backbone.conv1.in_channels == 1 and m.backbone.fc.out_features == 5
    assert m(torch.full((2, 1, 64, 64), 0.7)).shape == (2, 5)
    with pytest.raises(FileNotFoundError, match="RANDOM"):
        build("resnet18", (64, 64), pretrained="require")
    build("resnet18", (64, 64), pretrained="none")
    assert "WARNING" not in capsys.readouterr().err


def test_cached_imagenet_weights_are_used_and_summed(tmp_path, monkeypatch):
    import torchvision
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    ref = torchvision.models.resnet18()
    ck = tmp_path / "torch" / "hub" / "checkpoints"
    ck.mkdir(parents=True)
    torch.save(ref.state_dict(), ck / "resnet18-f37072fd.pth")
    m, info = build("resnet18", (64, 64), pretrained="require")
    assert info["init"].startswith("ImageNet")
    torch.testing.assert_close(m.backbone.conv1.weight, ref.conv1.weight.sum(dim=1, keepdim=True))
    torch.testing.assert_close(m.backbone.layer1[0].conv1.weight, ref.layer1[0].conv1.weight)


def test_resnet18_exports_static(tmp_path):
    m, _ = build("resnet18", (64, 64), pretrained="none")
    m.eval()
    p = tmp_path / "r.onnx"
    export_onnx(m, p, (64, 64))
    check_graph(p, (64, 64), strict_ops=True)
    x = np.random.default_rng(1).uniform(0.3, 1.5, (2, 1, 64, 64)).astype(np.float32)
    assert verify(p, m, x) < 1e-4


def test_trained_folder_and_card(trained, prepared):
    card = tomllib.loads((trained / "model.toml").read_text())
    assert tuple(card) == CARD_KEYS
    assert set(card["input"]) == {"name", "shape", "dtype", "unit"}
    assert card["input"] == {"name": "depth", "shape": [1, 1, 32, 32], "dtype": "f32", "unit": "m"}
    assert set(card["output"]) == {"order", "scale", "offset"}
    assert card["output"]["order"] == ["x", "y", "z", "ry", "rz"]
    np.testing.assert_allclose(card["output"]["scale"], [0.105, 0.105, 0.105, 0.349, 0.349])
    np.testing.assert_allclose(card["output"]["offset"], [0, 0.6, 0, 0, 0], atol=1e-12)
    prep_toml = tomllib.loads((prepared / "prepare.toml").read_text())
    assert card["preprocess"] == prep_toml["preprocess"]
    for k in ("envelope_min", "envelope_max", "resolution"):
        assert card[k] == prep_toml[k]
    assert card["members"] == ["member-0.onnx", "member-1.onnx"]
    te = card["test_errors"]
    assert te["set"] == "test" and te["rows"] == 32
    for who in ("member-0", "member-1", "ensemble"):
        assert {"x_median_mm", "x_p95_mm", "ry_median_deg", "rz_p95_deg", "E_median_mm", "E_p95_mm"} <= set(te[who])
    assert te["training"]["arch"] == "compact" and te["training"]["onnx_vs_pytorch_max_abs_diff"] < 1e-4
    for f in ("member-0.onnx", "member-1.onnx", "history-member-0.csv", "history-member-1.csv",
              "test-errors.csv", "checkpoints/member-0.pt", "checkpoints/.gitignore"):
        assert (trained / f).is_file(), f
    hist = (trained / "history-member-0.csv").read_text().splitlines()
    assert hist[0].startswith("member,epoch,lr,train_loss,val_loss") and len(hist) == 2
    csv_rows = (trained / "test-errors.csv").read_text().splitlines()
    assert len(csv_rows) == 4 and csv_rows[0].startswith("set,model,rows,")


def test_onnx_matches_pytorch_on_real_rows(trained, prepared):
    from plyfollow_train.train import load_checkpoint
    p = Prepared(prepared)
    x = np.array(p.inputs[:6])
    for k in range(2):
        m, _, _ = load_checkpoint(trained / "checkpoints" / f"member-{k}.pt")
        sess = ort_session(trained / f"member-{k}.onnx")
        with torch.no_grad():
            for i in range(len(x)):
                a = sess.run(None, {"depth": x[i:i + 1]})[0]
                b = m(torch.from_numpy(x[i:i + 1])).numpy()
                assert np.abs(a - b).max() < 1e-4


def test_smoke_outputs(trained, prepared, tmp_path):
    from plyfollow_train.cli import main
    assert main(["smoke", "--model", str(trained), "--prepared", str(prepared), "--rows", "5",
                 "--out", str(tmp_path)]) == 0
    out, raw, mem = (np.load(tmp_path / f) for f in ("ort-outputs.npy", "ort-raw.npy", "ort-members.npy"))
    assert out.shape == (5, 5) and raw.shape == (2, 5, 5) and mem.shape == (2, 5, 5)
    card = tomllib.loads((trained / "model.toml").read_text())
    phys = raw * np.array(card["output"]["scale"]) + np.array(card["output"]["offset"])
    np.testing.assert_allclose(mem, phys, atol=1e-6)
    np.testing.assert_allclose(out, phys.mean(axis=0), atol=1e-6)


def test_export_command_rebuilds_the_card(trained, prepared, tmp_path):
    import shutil
    from plyfollow_train.cli import main
    d = tmp_path / "copy"
    shutil.copytree(trained, d)
    (d / "model.toml").unlink()
    assert main(["export", "--out", str(d), "--prepared", str(prepared), "--split",
                 str(prepared / "split.csv"), "--threads", "1"]) == 0
    a = tomllib.loads((trained / "model.toml").read_text())
    b = tomllib.loads((d / "model.toml").read_text())
    assert a["test_errors"]["ensemble"] == b["test_errors"]["ensemble"]


def test_train_refuses_to_overwrite(trained, prepared, capsys):
    from plyfollow_train.cli import main
    with pytest.raises(SystemExit, match="exists"):
        main(["train", "--prepared", str(prepared), "--split", str(prepared / "split.csv"),
              "--out", str(trained), "--epochs", "1"])


def _train_args(prepared, out, *extra):
    return ["train", "--prepared", str(prepared), "--split", str(prepared / "split.csv"), "--arch", "compact",
            "--out", str(out), "--members", "2", "--epochs", "1", "--batch", "16", "--threads", "1",
            "--seed", "3", *extra]


def test_resume_loads_finished_members_and_trains_the_rest(trained, prepared, tmp_path):
    import shutil
    from plyfollow_train.cli import main
    d = tmp_path / "interrupted"
    shutil.copytree(trained, d)
    (d / "model.toml").unlink()
    (d / "checkpoints" / "member-1.pt").unlink()
    before = (d / "checkpoints" / "member-0.pt").read_bytes()
    assert main(_train_args(prepared, d, "--resume")) == 0
    card = tomllib.loads((d / "model.toml").read_text())
    assert card["test_errors"]["training"]["resumed_members"] == [0]
    assert (d / "checkpoints" / "member-0.pt").read_bytes() == before
    assert (d / "checkpoints" / "member-1.pt").exists()


def test_resume_refuses_a_checkpoint_of_other_options(trained, prepared, tmp_path):
    import shutil
    from plyfollow_train.cli import main
    d = tmp_path / "other"
    shutil.copytree(trained, d)
    (d / "model.toml").unlink()
    with pytest.raises(SystemExit, match=r"member-0\.pt: trained with batch = 16, this run has 32"):
        main(_train_args(prepared, d, "--resume", "--batch", "32"))
