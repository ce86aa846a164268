"""onnxruntime over the first K rows of a prepared folder with a model folder, for the Rust side's
tract-vs-onnxruntime check. Writes into `out`:

- `ort-outputs.npy`  float32 [K, 5]: the ensemble's de-normalised estimate (mean over members
  of output · scale + offset, computed in float64), in the card's order [x, y, z, ry, rz];
- `ort-raw.npy`      float32 [M, K, 5]: each member's raw (normalised) output;
- `ort-members.npy`  float32 [M, K, 5]: each member's de-normalised output;
- `ort-outputs.toml`: what was run (model, prepared folder, rows, members, versions).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

from .data import DataError, Prepared
from .export import CARD_KEYS, INPUT_NAME, OUTPUT_NAME, ort_session


def read_card(model_dir: Path) -> dict:
    path = model_dir / "model.toml"
    if not path.is_file():
        raise DataError(f"{path}: missing")
    card = tomllib.loads(path.read_text())
    extra = [k for k in card if k not in CARD_KEYS]
    if extra:
        raise DataError(f"{path}: unknown keys {extra}")
    return card


def run_smoke(model_dir: str | Path, prepared_dir: str | Path, rows: int, out: str | Path | None = None) -> dict:
    import onnxruntime
    model_dir, out = Path(model_dir), Path(out or model_dir)
    card = read_card(model_dir)
    prepared = Prepared(prepared_dir)
    shape = list(prepared.input_shape)
    if card["input"]["shape"] != shape:
        raise DataError(f"{model_dir / 'model.toml'}: input.shape {card['input']['shape']} differs from "
                        f"{prepared.toml_path}'s input_shape {shape}")
    k = min(rows, prepared.frames)
    x = np.asarray(prepared.inputs[:k], np.float32)
    scale = np.asarray(card["output"]["scale"], np.float64)
    offset = np.asarray(card["output"]["offset"], np.float64)
    members = card.get("members") or ["model.onnx"]
    raw = np.zeros((len(members), k, 5), np.float32)
    for m, name in enumerate(members):
        sess = ort_session(model_dir / name)
        for i in range(k):
            raw[m, i] = sess.run([OUTPUT_NAME], {INPUT_NAME: x[i:i + 1]})[0][0]
    phys = raw.astype(np.float64) * scale + offset
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "ort-outputs.npy", phys.mean(axis=0).astype(np.float32))
    np.save(out / "ort-raw.npy", raw)
    np.save(out / "ort-members.npy", phys.astype(np.float32))
    from .tomlw import dumps
    (out / "ort-outputs.toml").write_text(dumps({
        "model": str(model_dir.resolve()), "prepared": str(prepared.folder.resolve()), "rows": k,
        "first_row": 0, "members": members, "onnxruntime": onnxruntime.__version__,
        "files": {"ort-outputs.npy": f"float32 [{k}, 5] ensemble mean, de-normalised (m, rad)",
                  "ort-raw.npy": f"float32 [{len(members)}, {k}, 5] raw member outputs (normalised)",
                  "ort-members.npy": f"float32 [{len(members)}, {k}, 5] member outputs, de-normalised"}}))
    return {"rows": k, "members": len(members), "out": str(out)}
