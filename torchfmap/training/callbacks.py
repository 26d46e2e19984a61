"""Callbacks: a one-line report per validation (for logs that outlive the progress bar), and an
early stop at a given step that keeps the schedule of the full run (for recipe comparisons)."""
from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import lightning as L

__all__ = ["TrainingReport", "StopAtStep"]


class TrainingReport(L.Callback):
    """Prints, after every validation during fitting, one line::

        [step 500/5000] train/loss 12.3 (mean of the last 500 steps) val/geo_err 7.81 (best 7.81) 1.62 steps/s 5.1 min

    and keeps the history (``self.history``: dicts of step, train_loss, val_geo_err, steps_per_s,
    elapsed_s; rank zero only), also appended as JSON lines to ``path`` when given; every rank keeps
    ``self.last_val`` = (step, val/geo_err) of the latest validation.
    """

    def __init__(self, path: str | Path | None = None) -> None:
        super().__init__()
        self.path = Path(path) if path is not None else None
        self.history: list[dict[str, Any]] = []
        self.start_step: int | None = None
        self.last_val: tuple[int, float] | None = None  # (step, val/geo_err) of the latest validation in fit
        self._losses: list[float] = []
        self._t0 = self._t_last = self._t_val = 0.0
        self._step_last = 0

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.start_step = int(trainer.global_step)
        self._t0 = self._t_last = time.perf_counter()
        self._step_last = self.start_step

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int) -> None:
        loss = outputs.get("loss") if isinstance(outputs, dict) else outputs
        if loss is not None:
            v = float(loss.detach()) if hasattr(loss, "detach") else float(loss)
            if math.isfinite(v):
                self._losses.append(v)

    def on_validation_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._t_val = time.perf_counter()

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.sanity_checking or trainer.state.fn != "fit":
            return
        err = trainer.callback_metrics.get("val/geo_err")  # synced across ranks
        err = float(err) if err is not None else float("nan")
        now, step = time.perf_counter(), int(trainer.global_step)
        self.last_val = (step, err)  # on every rank, so that all take the same decisions afterwards
        if not trainer.is_global_zero:
            return
        # training steps per second since the last report, validation time excluded
        rate = (step - self._step_last) / max(self._t_val - self._t_last, 1e-9)
        loss = sum(self._losses) / len(self._losses) if self._losses else float("nan")
        best = min([h["val_geo_err"] for h in self.history if math.isfinite(h["val_geo_err"])] + [err]) if math.isfinite(err) else err
        rec = {"step": step, "train_loss": loss, "val_geo_err": err, "steps_per_s": rate, "elapsed_s": now - self._t0}
        self.history.append(rec)
        total = trainer.max_steps if trainer.max_steps and trainer.max_steps > 0 else "?"
        line = (f"[step {step}/{total}] train/loss {loss:.4g} (mean of {len(self._losses)} steps)  "
                f"val/geo_err {err:.2f} (best {best:.2f})  {rate:.2f} steps/s  {(now - self._t0) / 60:.1f} min")
        bar = trainer.progress_bar_callback
        if bar is not None and trainer.progress_bar_callback.is_enabled:
            bar.print(line)  # on its own line, above the bar
        else:
            print(line, flush=True)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as fh:
                fh.write(json.dumps(rec) + "\n")
        self._losses.clear()
        self._t_last, self._step_last = time.perf_counter(), step


class StopAtStep(L.Callback):
    """Stops fitting after the first validation at or past ``step``.

    Unlike a smaller ``max_steps``, the learning-rate schedule stays that of the full run, so a
    recipe stopped at step N is comparable with the full run's validation at step N.
    """

    def __init__(self, step: int) -> None:
        super().__init__()
        self.step = int(step)

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.sanity_checking and trainer.state.fn == "fit" and trainer.global_step >= self.step:
            trainer.should_stop = True
