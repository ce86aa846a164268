"""Optuna search over the learning rate and the batch size (the paper's two hyper-parameters) on
one fold, TPE sampler, MedianPruner on the per-epoch validation loss. Under torchrun rank 0
drives the study and broadcasts each trial's parameters and prune decisions."""

from __future__ import annotations

import json
import math
import time
from dataclasses import replace
from pathlib import Path

import optuna

from .data import Prepared, Split
from .dist import Context
from .train import TrainConfig, train_member


def run_search(prepared: Prepared, split: Split, base: TrainConfig, ctx: Context, trials: int,
               lr_range: tuple[float, float], batches: list[int], fold: int, out: Path | None,
               startup_trials: int = 3, warmup_epochs: int = 3, storage: str | None = None,
               study_name: str = "plyfollow") -> dict | None:
    study = None
    if ctx.main:
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        study = optuna.create_study(
            direction="minimize", study_name=study_name, storage=storage, load_if_exists=storage is not None,
            sampler=optuna.samplers.TPESampler(seed=base.seed),
            pruner=optuna.pruners.MedianPruner(n_startup_trials=startup_trials, n_warmup_steps=warmup_epochs))
    for t in range(trials):
        trial, params = None, None
        if ctx.main:
            trial = study.ask()
            params = {"lr": trial.suggest_float("lr", lr_range[0], lr_range[1], log=True),
                      "batch": trial.suggest_categorical("batch", batches)}
        params = ctx.broadcast(params)
        cfg = replace(base, lr=params["lr"], batch=params["batch"])
        ctx.log(f"trial {t + 1}/{trials}: lr {cfg.lr:.3g}, batch {cfg.batch}")

        def on_epoch(epoch: int, val_loss: float) -> bool:
            trial.report(val_loss, epoch)
            return trial.should_prune()
        t0 = time.perf_counter()
        try:
            _, summary = train_member(prepared, split, fold, cfg, ctx, on_epoch=on_epoch)
        except FloatingPointError as e:  # a diverging learning rate is a failed trial, not a crash
            ctx.log(f"trial {t + 1}: failed: {e}")
            if ctx.main:
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
            continue
        if ctx.main:
            if summary["stop"] == "pruned":
                study.tell(trial, state=optuna.trial.TrialState.PRUNED)
            else:
                study.tell(trial, summary["best_val_loss"])
            ctx.log(f"trial {t + 1}: best val loss {summary['best_val_loss']:.5f} after "
                    f"{summary['epochs_run']} epochs ({summary['stop']}), {time.perf_counter() - t0:.0f} s")
    if not ctx.main:
        return None
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    result = {
        "arch": base.arch, "fold": fold, "prepared": str(prepared.folder), "split": str(split.path),
        "max_epochs": base.epochs, "lr_range": list(lr_range), "batches": batches,
        "trials": [{"number": t.number, "state": t.state.name, "params": t.params,
                    "value": t.value if t.value is not None and math.isfinite(t.value) else None,
                    "epochs": len(t.intermediate_values)} for t in study.trials],
    }
    if done:
        best = study.best_trial
        result["best"] = {"number": best.number, "value": best.value, **best.params}
        ctx.log(f"best: trial {best.number}, lr {best.params['lr']:.3g}, batch {best.params['batch']}, "
                f"val loss {best.value:.5f}  →  train with --lr {best.params['lr']:.3g} --batch {best.params['batch']}")
    else:
        result["best"] = None
        ctx.log("no trial completed (all pruned or failed)")
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
        ctx.log(f"{out}: written")
    return result
