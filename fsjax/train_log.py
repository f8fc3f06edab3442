"""What a training run reports while it runs: a progress bar, ``metrics.jsonl`` and TensorBoard.

:func:`fsjax.train.fit` writes through a :class:`TrainLog` by default (process 0 only), so a run
started from Python logs exactly as ``fsjax train`` does. Values arrive in groups of steps
(``fit`` fetches metrics from the device every ``log_every`` steps, not every step).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path


class TrainLog:
    """``OUT/metrics.jsonl`` (one JSON object per step and per validation), ``OUT/tensorboard/``
    (``train/loss``, ``train/lr``, ``train/grad_norm``, ``val/<metric>``) and a tqdm bar on
    stderr showing loss, lr, images/s and the ETA.

    Args:
      out_dir: the run's folder.
      total_steps: the run's last step (for the bar and its ETA).
      start_step: the step the run starts (or resumes) from.
      batch_size: global batch size (for images/s).
      steps_per_epoch: to write each record's fractional epoch.
      progress: show the bar.
      files: write metrics.jsonl and TensorBoard events.
    """

    def __init__(self, out_dir: Path, total_steps: int, start_step: int, batch_size: int,
                 steps_per_epoch: int, progress: bool = True, files: bool = True):
        self.path = Path(out_dir) / "metrics.jsonl"
        self.batch_size = batch_size
        self.steps_per_epoch = steps_per_epoch
        self._last = (start_step, time.perf_counter())
        self._board = None
        if files:
            from fsjax.event_file import ScalarWriter
            self._board = ScalarWriter(Path(out_dir) / "tensorboard")
        self._bar = None
        if progress:
            from tqdm import tqdm
            self._bar = tqdm(total=total_steps, initial=start_step, desc="train", unit="step",
                             dynamic_ncols=True, file=sys.stderr, smoothing=0.1)
        self.files = files

    def steps(self, records: list[tuple[int, dict]]) -> None:
        """Log ``[(step, {"loss", "lr", "grad_norm"} floats), ...]`` (consecutive steps)."""
        if not records:
            return
        step, now = records[-1][0], time.perf_counter()
        images_per_s = (step - self._last[0]) * self.batch_size / max(now - self._last[1], 1e-9)
        self._last = (step, now)
        if self.files:
            with self.path.open("a") as log:
                for done, values in records:
                    log.write(json.dumps({"step": done, "epoch": done / self.steps_per_epoch,
                                          **values, "images_per_s": images_per_s}) + "\n")
                    for key in ("loss", "lr", "grad_norm"):
                        self._board.add_scalar(f"train/{key}", values[key], done)
            self._board.flush()
        if self._bar is not None:
            values = records[-1][1]
            self._bar.update(step - self._bar.n)
            self._bar.set_postfix(loss=f"{values['loss']:.4f}", lr=f"{values['lr']:.2e}",
                                  img_s=f"{images_per_s:.1f}")

    def validation(self, epoch: int, metrics: dict) -> None:
        """Log one epoch's validation metrics (a line above the bar, a record, scalars)."""
        line = "  ".join(f"{k} {v:.4f}" for k, v in metrics.items() if k != "n_images")
        (self._bar.write if self._bar is not None else print)(f"epoch {epoch}: val {line}",
                                                              file=sys.stderr)
        if self.files:
            with self.path.open("a") as log:
                log.write(json.dumps({"epoch": epoch, "val": metrics}) + "\n")
            for key, value in metrics.items():
                self._board.add_scalar(f"val/{key}", value, epoch)
            self._board.flush()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        if self._board is not None:
            self._board.close()
