import shutil

import numpy as np
import pytest

from plyfollow_train.data import DataError, Prepared, RowsDataset, read_split


def copy(prepared, tmp_path):
    dst = tmp_path / "p"
    shutil.copytree(prepared, dst)
    return dst


def test_loads_and_splits(prepared):
    p = Prepared(prepared)
    assert p.inputs.shape == (160, 1, 32, 32) and p.labels.shape == (160, 5)
    assert p.preprocess["crop"]["width"] == 512
    s = read_split(prepared / "split.csv", p)
    assert len(s.sets["test"]) == 32 and len(s.sets["trainval"]) == 128
    for k in range(3):
        assert len(np.intersect1d(s.train[k], s.val[k])) == 0
        assert len(s.train[k]) + len(s.val[k]) == 128
    # the three validation sets are disjoint, and no test row trains
    assert len(np.intersect1d(s.val[0], s.val[1])) == 0
    assert len(np.intersect1d(s.sets["test"], s.train[0])) == 0


def test_batched_read_keeps_order(prepared):
    p = Prepared(prepared)
    ds = RowsDataset(p, np.array([9, 3, 150, 4]))
    items = ds.__getitems__([2, 0, 3, 1])
    for (x, y, row), want in zip(items, [150, 9, 4, 3]):
        assert row == want
        np.testing.assert_array_equal(x.numpy(), p.inputs[want])
        np.testing.assert_allclose(y.numpy(), p.envelope.normalise(p.labels[want]), atol=1e-6)
    x, _, row = ds[1]
    assert row == 3 and np.array_equal(x.numpy(), p.inputs[3])


def test_frame_mismatch_names_both_files_and_row(prepared, tmp_path):
    d = copy(prepared, tmp_path)
    lines = (d / "split.csv").read_text().splitlines()
    f = lines[6].split(",")
    f[1] = "frames/g9/elsewhere.png"
    lines[6] = ",".join(f)
    (d / "split.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as e:
        read_split(d / "split.csv", Prepared(d))
    msg = str(e.value)
    assert "split.csv" in msg and "index.csv" in msg and "row 5" in msg and "frames/g9/elsewhere.png" in msg


def test_frames_mismatch_between_toml_and_arrays(prepared, tmp_path):
    d = copy(prepared, tmp_path)
    t = (d / "prepare.toml").read_text().replace("frames = 160", "frames = 150")
    (d / "prepare.toml").write_text(t)
    with pytest.raises(DataError, match=r"inputs.npy.*160 rows.*frames = 150"):
        Prepared(d)


def test_wrong_shape_dtype_and_missing(prepared, tmp_path):
    d = copy(prepared, tmp_path)
    np.save(d / "labels.npy", np.zeros((160, 4), np.float32))
    with pytest.raises(DataError, match=r"labels.npy: shape \[160, 4\], want \[160, 5\]"):
        Prepared(d)
    np.save(d / "labels.npy", np.zeros((160, 5), np.float64))
    with pytest.raises(DataError, match="labels.npy: dtype float64"):
        Prepared(d)
    (d / "labels.npy").unlink()
    with pytest.raises(DataError, match="labels.npy: missing"):
        Prepared(d)
    with pytest.raises(DataError, match="not found"):
        Prepared(tmp_path / "nowhere")


def test_bad_split_values(prepared, tmp_path):
    d = copy(prepared, tmp_path)
    text = (d / "split.csv").read_text()
    (d / "split.csv").write_text(text.replace(",trainval,", ",holdout,", 1))
    with pytest.raises(DataError, match="set 'holdout'"):
        read_split(d / "split.csv", Prepared(d))
    (d / "split.csv").write_text(text.replace("row,frame", "row,path", 1))
    with pytest.raises(DataError, match="header"):
        read_split(d / "split.csv", Prepared(d))


def test_split_may_list_some_rows(prepared, tmp_path):
    d = copy(prepared, tmp_path)
    lines = (d / "split.csv").read_text().splitlines()
    (d / "split.csv").write_text("\n".join(lines[:1] + lines[1::2]) + "\n")
    s = read_split(d / "split.csv", Prepared(d))
    assert sum(len(r) for r in s.sets.values()) == 80


def test_normalisation_round_trip(prepared):
    p = Prepared(prepared)
    env = p.envelope
    np.testing.assert_allclose(env.scale, [0.105, 0.105, 0.105, 0.349, 0.349])
    np.testing.assert_allclose(env.offset, [0, 0.6, 0, 0, 0], atol=1e-12)
    labels = np.asarray(p.labels, np.float64)
    n = env.normalise(labels)
    assert n.min() >= -1 - 1e-6 and n.max() <= 1 + 1e-6
    np.testing.assert_allclose(env.denormalise(n), labels, atol=1e-6)
    np.testing.assert_allclose(env.normalise(env.min), -1) and np.testing.assert_allclose(env.normalise(env.max), 1)


def test_zero_range_axis():
    from plyfollow_train.data import Envelope
    env = Envelope(np.array([-1, 0, 0, 0, -0.3]), np.array([1, 0, 0, 0, 0.3]), np.ones(5))
    n = env.normalise(np.array([[0.5, 0, 0, 0, 0.15]]))
    np.testing.assert_allclose(n, [[0.5, 0, 0, 0, 0.5]])
    np.testing.assert_allclose(env.denormalise(n), [[0.5, 0, 0, 0, 0.15]])


def test_toml_writer_round_trips():
    import tomllib

    from plyfollow_train.tomlw import dumps
    doc = {"name": 'a "quoted" \\ name\nwith ü', "n": 3, "f": 0.1, "neg": -2.5e-9, "b": True,
           "arr": [1, 2, 3], "mixed": [[1.0, 2.0], [3.0]], "inline": [{"u": 1}, {"u": 2}],
           "t": {"x": 1.0, "member-0": {"E_median_mm": 4.25}, "odd key": "v"},
           "tables": [{"a": 1, "sub": {"b": 2}}, {"a": 3}], "empty": {}}
    assert tomllib.loads(dumps(doc)) == doc
