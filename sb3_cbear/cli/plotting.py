"""The learning-curve PNG of a ``train`` run (matplotlib's Agg backend, imported when called)."""

from __future__ import annotations

import os
from typing import Any


def plot_learning_curve(progress_csv: str, out_png: str, eval_history: list[dict] | None = None, title: str = "") -> str:
    """Plot return, classifier accuracy and OOD rate against gradient steps (a panel says n/a when its key
    was never logged). Uses matplotlib's Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    df = pd.DataFrame()
    if os.path.isfile(progress_csv) and os.path.getsize(progress_csv) > 0:
        try:
            df = pd.read_csv(progress_csv)
        except (pd.errors.EmptyDataError, pd.errors.ParserError):
            df = pd.DataFrame()
    xcol = next((c for c in ("time/gradient_steps", "time/total_timesteps", "train/n_updates") if c in df.columns), None)

    def series(key: str) -> tuple[Any, Any] | None:
        if key not in df.columns:
            return None
        sub = df[[key] + ([xcol] if xcol else [])].dropna(subset=[key])
        if sub.empty:
            return None
        x = sub[xcol] if xcol else sub.index
        return x, sub[key]

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    panels = [
        ("eval/mean_reward", "evaluation return"),
        ("train/classifier_accuracy", "classifier accuracy"),
        ("monitor/ood_rate", "OOD rate"),
    ]
    for ax, (key, label) in zip(axes, panels, strict=True):
        ax.set_title(label)
        ax.set_xlabel("gradient steps")
        data = series(key)
        std = None
        if key == "eval/mean_reward" and eval_history:  # exact evaluation steps from the callback
            data = ([h["step"] for h in eval_history], [h["mean_reward"] for h in eval_history])
            std = [h.get("std_reward", 0.0) for h in eval_history]
        if data is None:
            ax.text(0.5, 0.5, f"n/a\n({key} not logged)", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        x, y = data
        ax.plot(list(x), list(y), marker="o" if len(y) < 30 else None)
        if std is not None:
            import numpy as np

            ax.fill_between(list(x), np.asarray(y) - np.asarray(std), np.asarray(y) + np.asarray(std), alpha=0.2)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
    return out_png
