"""Figures: tracking errors of both axes, as in the paper's Figs. 6-8."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hilservo.loop.signal_log import INDEX, blocks


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _per_axis(data: np.ndarray, path: Path | str, title: str, draw) -> None:
    """Two stacked panels over the measured cycles' time, X then Y; ``draw(ax, axis, i, t, ok)``."""
    plt = _pyplot()
    ok = data[:, INDEX["enc_ok"]] == 1.0
    t = data[ok, INDEX["t_s"]]
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 5.2), sharex=True)
    for i, (ax, axis) in enumerate(zip(axes, ("x", "y"))):
        draw(ax, axis, i, t, ok)
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    if title:
        axes[0].set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


FULL_RATE_ROWS = 250_000  # up to this many cycles (100 s at 0.4 ms) a figure draws every one
ENVELOPE_BINS = 4000  # a longer run: the least and the greatest error of each of this many spans


def error_envelope(data: np.ndarray, bins: int = ENVELOPE_BINS, kept=None) -> tuple[np.ndarray, dict]:
    """Per span of ``len(data) / bins`` cycles: its start time, and per axis the least and the greatest
    tracking error (um) where the encoder was read (NaN where it never was), in one pass of ``blocks``
    (``kept``: a keep policy's blocks of the rows kept, ``hilservo.loop.keep.kept_blocks``)."""
    n = len(data)
    size = max(1, -(-n // bins))
    count = -(-n // size)
    low = {a: np.full(count, np.inf) for a in "xy"}
    high = {a: np.full(count, -np.inf) for a in "xy"}
    start = 0
    for block in blocks(data) if kept is None else kept:
        rows = start + np.arange(len(block)) if kept is None else block[:, INDEX["cycle"]].astype(np.int64)
        which = rows // size
        ok = block[:, INDEX["enc_ok"]] == 1.0
        for a in "xy":
            e = block[ok, INDEX[f"e_{a}_m"]] * 1e6
            np.minimum.at(low[a], which[ok], e)
            np.maximum.at(high[a], which[ok], e)
        start += len(block)
    t = np.arange(count) * size * float(data[1, INDEX["t_s"]] - data[0, INDEX["t_s"]]) if n > 1 else np.zeros(count)
    for a in "xy":
        low[a][~np.isfinite(low[a])] = np.nan
        high[a][~np.isfinite(high[a])] = np.nan
    return t, {a: (low[a], high[a]) for a in "xy"}


def tracking_errors(data: np.ndarray, path: Path | str, title: str = "", kept=None) -> None:
    """The tracking errors of a run: every cycle, or for a long run (or one under a keep policy, whose
    ``kept`` blocks are its rows kept) their envelope (``error_envelope``), so that a figure of a day costs
    what one of a minute does."""
    if len(data) > FULL_RATE_ROWS or kept is not None:
        t, spans = error_envelope(data, kept=kept)
        plt = _pyplot()
        fig, axes = plt.subplots(2, 1, figsize=(7.5, 5.2), sharex=True)
        for ax, axis in zip(axes, ("x", "y")):
            ax.fill_between(t, *spans[axis], step="post", lw=0.0, alpha=0.8)
            ax.set_ylabel(f"{axis.upper()} error (µm)")
            ax.axhline(0, color="k", lw=0.5)
            ax.grid(True, alpha=0.3)
        axes[-1].set_xlabel(f"time (s); each span of {t[1] - t[0]:.3g} s shaded from its least to its greatest "
                            "error")
        if title:
            axes[0].set_title(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return

    def draw(ax, axis, i, t, ok):
        ax.plot(t, data[ok, INDEX[f"e_{axis}_m"]] * 1e6, lw=0.8)
        ax.set_ylabel(f"{axis.upper()} error (µm)")
        ax.axhline(0, color="k", lw=0.5)

    _per_axis(data, path, title, draw)

COLOURS = {"arc": "tab:blue", "dob": "tab:orange", "pd": "tab:green", "csp": "tab:purple"}


def set_errors(logs: dict, summaries: dict, path: Path | str, title: str = "") -> None:
    """Tracking errors of one set, each controller in its own row, X and Y side by side (Figs. 6-8, 10,
    11, 13, 14, 16); an unstable run is drawn clipped, marked as such."""
    plt = _pyplot()
    names = list(logs)
    fig, axes = plt.subplots(len(names), 2, figsize=(10, 2.3 * len(names) + 0.6), sharex=True, squeeze=False)
    for row, name in enumerate(names):
        data = logs[name]
        ok = data[:, INDEX["enc_ok"]] == 1.0
        t = data[ok, INDEX["t_s"]]
        stable = summaries[name].get("stable", False)
        for col, axis in enumerate(("x", "y")):
            ax = axes[row][col]
            e = data[ok, INDEX[f"e_{axis}_m"]] * 1e6
            ax.plot(t, e, lw=0.7, color=COLOURS.get(name, "k"))
            if not stable:
                ax.set_ylim(-100, 100)
                ax.text(0.5, 0.5, "unstable", transform=ax.transAxes, ha="center", va="center", fontsize=14,
                        color="red", alpha=0.7)
            a = summaries[name]["axes"][axis]
            ax.set_title(f"{name.upper()}, {axis.upper()} axis: e_M {a['e_max_um']:.2f} um, "
                         f"L2[e] {a['l2_e_um']:.2f} um", fontsize=8)
            ax.set_ylabel("error (µm)")
            ax.grid(True, alpha=0.3)
            ax.axhline(0, color="k", lw=0.5)
    for col in range(2):
        axes[-1][col].set_xlabel("time (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def inertia_estimate(data: np.ndarray, path: Path | str, j_id: tuple[float, float], title: str = "") -> None:
    """J_hat of both axes over time against J_id (Fig. 15)."""
    def draw(ax, axis, i, t, ok):
        ax.plot(t, data[ok, INDEX[f"jhat_{axis}"]], lw=0.9, label="J_hat")
        ax.axhline(j_id[i], color="k", ls="--", lw=0.8, label="J_id")
        ax.set_ylabel(f"J_{axis} (V/(m/s²))")
        ax.legend(fontsize=8, loc="lower right")

    _per_axis(data, path, title, draw)
