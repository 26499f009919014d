"""Figures: tracking errors of both axes, as in the paper's Figs. 6-8."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hilservo.signal_log import INDEX


def tracking_errors(data: np.ndarray, path: Path | str, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = data[:, INDEX["enc_ok"]] == 1.0
    t = data[ok, INDEX["t_s"]]
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 5.2), sharex=True)
    for ax, axis in zip(axes, ("x", "y")):
        ax.plot(t, data[ok, INDEX[f"e_{axis}_m"]] * 1e6, lw=0.8)
        ax.set_ylabel(f"{axis.upper()} error (µm)")
        ax.grid(True, alpha=0.3)
        ax.axhline(0, color="k", lw=0.5)
    axes[-1].set_xlabel("time (s)")
    if title:
        axes[0].set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
