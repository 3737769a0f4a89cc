"""Training plots: loss.png from a run's metrics.jsonl (matplotlib stays out of inference)."""

from __future__ import annotations

import json
import os
from pathlib import Path


def plot_losses(metrics_path: Path, out_png: Path) -> None:
    """loss.png: total and per-term training loss, and val loss, against iterations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not metrics_path.exists():
        return
    rows = [json.loads(line) for line in metrics_path.read_text().splitlines() if line.strip()]
    tr = [r for r in rows if r.get("kind") == "train"]
    va = [r for r in rows if r.get("kind") == "val"]
    if not tr:
        return
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    it = [r["iteration"] for r in tr]
    axes[0].plot(it, [r["loss"] for r in tr], label="train", lw=1)
    if va:
        axes[0].plot([r["iteration"] for r in va], [r["loss"] for r in va], "o-", label="val")
    axes[0].set(xlabel="iteration", ylabel="loss", yscale="log", title="total loss")
    axes[0].legend()
    cfg = tr[-1].get("weights", {})
    for k in ("vote", "sem", "center", "heading", "size"):
        w = cfg.get(k, 1.0)
        axes[1].plot(it, [r[k] * w for r in tr], label=f"{w:g} x {k}", lw=1)
    axes[1].set(xlabel="iteration", yscale="log", title="weighted terms (train)")
    axes[1].legend()
    fig.tight_layout()
    tmp = out_png.with_name(f".{out_png.stem}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, out_png)
