"""What a run logs: ``RUN_DIR/metrics.jsonl`` (one JSON line every ``train.log_every`` steps), TensorBoard scalars
where tensorboard is installed, and the loss curve ``RUN_DIR/loss.png``. Only rank 0 writes."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["MetricsLog", "plot_loss_curves"]


class MetricsLog:
    """The run's metric records: kept in :attr:`history` on every rank, written by the main one."""

    def __init__(self, run_dir: Path, is_main: bool):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.is_main = is_main
        self.history: list[dict] = []
        self.tb = None

    def open(self, fresh: bool) -> None:
        """Start writing: a ``fresh`` run (step 0) starts a new file; a resumed one rewrites the file to its
        :attr:`history` (dropping lines written after the checkpoint it resumed from). Opens TensorBoard."""
        if not self.is_main:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if fresh:
            self.path.unlink(missing_ok=True)
        else:
            tmp = self.path.with_name(f"metrics.jsonl.tmp-{os.getpid()}")
            tmp.write_text("".join(json.dumps(h) + "\n" for h in self.history))
            os.replace(tmp, self.path)
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception:  # tensorboard is optional
            return
        self.tb = SummaryWriter(log_dir=str(self.path.parent / "tensorboard"))

    def log(self, record: dict) -> None:
        """Keep ``record`` (a dict with ``step``); the main rank appends it to the file and to TensorBoard."""
        self.history.append(record)
        if not self.is_main:
            return
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k != "step":
                    self.tb.add_scalar(f"train/{k}", v, record["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
            self.tb = None


def plot_loss_curves(history: Sequence[dict], path: Path) -> None:
    """PNG of the training loss (raw and smoothed) and the learning rate against the step (atomic write)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    steps = np.array([h["step"] for h in history])
    loss = np.array([h["loss"] for h in history])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(steps, loss, lw=0.8, alpha=0.5, label="loss")
    if len(loss) >= 5:
        k = max(2, len(loss) // 20)
        smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1 :], smooth, lw=1.8, label=f"loss (mean of {k})")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log" if loss.min() > 0 else "linear")
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(steps, [h["lr"] for h in history], color="gray", lw=0.8, ls="--", label="lr")
    ax2.set_ylabel("learning rate")
    ax.legend(loc="upper right")
    ax.set_title("training loss")
    fig.tight_layout()
    tmp = path.with_name(f"{path.stem}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
