"""Training one member, and the whole ensemble.

Schedule (the paper's, Sec. 3.3): Adam at `lr`; after `patience` (5) epochs without a new best
validation loss the learning rate is divided by 10; at the next such plateau training stops; at
most `epochs` (45) epochs. The weights of the best validation epoch are kept.
"""

from __future__ import annotations

import copy
import csv
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import DataLoader, RandomSampler
from torch.utils.data.distributed import DistributedSampler

from . import AXES
from .augment import AugmentConfig, augment
from .data import Prepared, RowsDataset, Split, depth_stats
from .dist import Context, seed_everything
from .loss import PlyLoss
from .metrics import UNITS, error_stats, short
from .models import DepthModel, build


@dataclass
class TrainConfig:
    arch: str = "compact"
    epochs: int = 45
    lr: float = 1e-4
    batch: int = 64                 # global batch (split over the processes under torchrun)
    alpha: float = 1.0
    beta: float = 1.0
    loss_units: str = "normalised"
    patience: int = 5
    min_rel_improvement: float = 1e-4
    seed: int = 0
    workers: int | None = None      # DataLoader workers; None: 0 on CPU, 4 per GPU process
    pretrained: str = "auto"
    amp: bool = False               # bf16 autocast on CUDA
    limit_batches: int | None = None  # batches per epoch (smoke tests)
    eval_batch: int = 128
    augment: AugmentConfig = field(default_factory=AugmentConfig)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["augment"] = self.augment.as_dict()
        return {k: v for k, v in d.items() if v is not None}


HISTORY_FIELDS = (["member", "epoch", "lr", "train_loss", "val_loss"]
                  + [f"val_{a}_median_{UNITS[a]}" for a in AXES]
                  + ["val_E_median_mm", "val_E_p95_mm", "seconds", "best", "event"])


@torch.no_grad()
def predict(model: torch.nn.Module, prepared: Prepared, rows: np.ndarray, ctx: Context,
            batch: int = 128, amp: bool = False) -> np.ndarray:
    """Normalised outputs [len(rows), 5] (float32) in `rows` order, the same on every rank."""
    model.eval()
    n = len(rows)
    chunk = math.ceil(n / ctx.world) if n else 0
    mine = rows[ctx.rank * chunk:(ctx.rank + 1) * chunk]
    out = torch.zeros(chunk, 5, device=ctx.device)
    for i in range(0, len(mine), batch):
        r = np.sort(mine[i:i + batch])
        order = np.argsort(np.argsort(mine[i:i + batch], kind="stable"), kind="stable")
        x = torch.from_numpy(np.array(prepared.inputs[r], np.float32)[order]).to(ctx.device)
        with _autocast(ctx, amp):
            out[i:i + len(r)] = model(x).float()
    return ctx.gather_rows(out, n).cpu().numpy()


def _autocast(ctx: Context, amp: bool):
    if amp and ctx.device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return torch.autocast(ctx.device.type, enabled=False)


def _fmt(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def train_member(prepared: Prepared, split: Split, member: int, cfg: TrainConfig, ctx: Context,
                 history_path: Path | None = None,
                 on_epoch: Callable[[int, float], bool] | None = None) -> tuple[DepthModel, dict]:
    """Trains member `member` on fold `member`'s train rows, validating on its val rows.
    `on_epoch(epoch, val_loss)` may return True to stop (Optuna pruning; its rank-0 answer counts).
    Returns the best-validation model (on ctx.device, eval mode) and a summary."""
    fold = member
    train_rows, val_rows = split.train[fold], split.val[fold]
    if len(train_rows) == 0 or len(val_rows) == 0:
        raise ValueError(f"{split.path}: fold{fold} has {len(train_rows)} train and {len(val_rows)} "
                         "val rows; both must be non-empty")
    if cfg.batch % ctx.world:
        raise ValueError(f"--batch {cfg.batch} is not a multiple of the {ctx.world} processes")
    seed = cfg.seed + 1000 * member
    seed_everything(seed)
    model, info = build(cfg.arch, (prepared.height, prepared.width), cfg.pretrained, log=ctx.log)
    mean, std = depth_stats(prepared, train_rows, seed=seed)
    model.set_depth_stats(mean, std)
    info.update(depth_mean_m=mean, depth_std_m=std)
    model.to(ctx.device)
    net: torch.nn.Module = model
    if ctx.distributed:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    loss_fn = PlyLoss(cfg.alpha, cfg.beta, cfg.loss_units, prepared.envelope.scale).to(ctx.device)
    val_labels = torch.from_numpy(prepared.envelope.normalise(np.asarray(prepared.labels[val_rows])))
    val_phys = np.asarray(prepared.labels[val_rows], np.float64)
    cpu_loss = PlyLoss(cfg.alpha, cfg.beta, cfg.loss_units, prepared.envelope.scale)

    ds = RowsDataset(prepared, train_rows)
    per_rank = cfg.batch // ctx.world
    if ctx.distributed:
        sampler = DistributedSampler(ds, ctx.world, ctx.rank, shuffle=True, seed=seed)
    else:
        sampler = RandomSampler(ds, generator=torch.Generator().manual_seed(seed))
    workers = cfg.workers if cfg.workers is not None else (4 if ctx.device.type == "cuda" else 0)
    loader = DataLoader(ds, batch_size=per_rank, sampler=sampler, num_workers=workers,
                        pin_memory=ctx.device.type == "cuda", persistent_workers=workers > 0,
                        drop_last=len(ds) // ctx.world >= 2 * per_rank)
    gen = torch.Generator(device=ctx.device).manual_seed(seed + 7 * ctx.rank + 1)

    ctx.log(f"member {member}: {cfg.arch}, fold{fold}: train {len(train_rows)} / val {len(val_rows)} rows, "
            f"batch {cfg.batch} ({ctx.world} × {per_rank}), lr {cfg.lr:g}, device {ctx.device}, "
            f"depth μ {mean:.3f} m σ {std:.3f} m, init: {info['init']}")
    hist_file = None
    writer = None
    if history_path is not None and ctx.main:
        hist_file = history_path.open("w", newline="")
        writer = csv.writer(hist_file)
        writer.writerow(HISTORY_FIELDS)
    lr = cfg.lr
    best, best_state, best_epoch, bad, reduced = math.inf, None, 0, 0, False
    epochs_run, stop_reason = 0, "max epochs"
    try:
        for epoch in range(1, cfg.epochs + 1):
            t0 = time.perf_counter()
            if ctx.distributed:
                sampler.set_epoch(epoch)
            net.train()
            tot = torch.zeros(2, device=ctx.device, dtype=torch.float64)
            for b, (x, y, _) in enumerate(loader):
                if cfg.limit_batches is not None and b >= cfg.limit_batches:
                    break
                x = x.to(ctx.device, non_blocking=True)
                y = y.to(ctx.device, non_blocking=True)
                with torch.no_grad():
                    x = augment(x, cfg.augment, gen)
                with _autocast(ctx, cfg.amp):
                    pred = net(x)
                loss = loss_fn(pred.float(), y)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                tot[0] += loss.detach().double() * len(x)
                tot[1] += len(x)
            if ctx.distributed:
                torch.distributed.all_reduce(tot)
            train_loss = float(tot[0] / tot[1].clamp(min=1))
            if not math.isfinite(train_loss):
                raise FloatingPointError(f"member {member} epoch {epoch}: training loss is {train_loss}; "
                                         f"try a smaller --lr than {lr:g}")
            ctx.sync_buffers(model)
            pred = predict(model, prepared, val_rows, ctx, cfg.eval_batch, cfg.amp)
            val_loss = float(cpu_loss(torch.from_numpy(pred), val_labels))
            stats = error_stats(prepared.envelope.denormalise(pred), val_phys)
            epochs_run = epoch
            event = ""
            improved = val_loss < best * (1 - cfg.min_rel_improvement)
            if improved:
                best, best_epoch, bad = val_loss, epoch, 0
                best_state = copy.deepcopy({k: v.detach().cpu() for k, v in model.state_dict().items()})
            else:
                bad += 1
                if bad >= cfg.patience:
                    if not reduced:
                        lr /= 10
                        for g in opt.param_groups:
                            g["lr"] = lr
                        reduced, bad, event = True, 0, "lr/10"
                    else:
                        event, stop_reason = "stop", f"second plateau ({cfg.patience} epochs without improvement)"
            secs = time.perf_counter() - t0
            ctx.log(f"member {member} epoch {epoch:2d}/{cfg.epochs} lr {opt.param_groups[0]['lr']:.1e} "
                    f"train {train_loss:.5f} val {val_loss:.5f}{' *' if improved else '  '} | val {short(stats)} "
                    f"| {secs:.1f} s{' | ' + event if event else ''}")
            if writer is not None:
                writer.writerow([_fmt(v) for v in
                                 [member, epoch, opt.param_groups[0]["lr"], train_loss, val_loss]
                                 + [stats[f"{a}_median_{UNITS[a]}"] for a in AXES]
                                 + [stats["E_median_mm"], stats["E_p95_mm"], secs, int(improved), event]])
                hist_file.flush()
            if event == "stop":
                break
            if on_epoch is not None and ctx.broadcast(bool(on_epoch(epoch, val_loss)) if ctx.main else None):
                stop_reason = "pruned"
                break
    finally:
        if hist_file is not None:
            hist_file.close()
    model.load_state_dict(best_state)
    model.eval()
    summary = {"member": member, "fold": fold, "epochs_run": epochs_run, "best_epoch": best_epoch,
               "best_val_loss": best, "stop": stop_reason, "final_lr": lr, **info}
    ctx.log(f"member {member}: best val loss {best:.5f} at epoch {best_epoch}; stopped: {stop_reason}")
    return model, summary


def save_checkpoint(path: Path, model: DepthModel, summary: dict, cfg: TrainConfig, prepared: Prepared) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ignore = path.parent / ".gitignore"
    if not ignore.exists():
        ignore.write_text("# training checkpoints: not part of a shipped model\n*\n")
    torch.save({"arch": model.arch, "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "input_hw": (prepared.height, prepared.width), "summary": summary, "config": cfg.as_dict()},
               path)


def load_checkpoint(path: Path) -> tuple[DepthModel, dict, dict]:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    model, _ = build(ck["arch"], tuple(ck["input_hw"]), pretrained="none")
    model.load_state_dict(ck["state_dict"])
    model.eval()
    return model, ck["summary"], ck["config"]
