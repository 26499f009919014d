"""A sweep's figures: each index against each parameter, and a heat map of e_M over a 2-D grid."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from hilservo.analysis.plots import _pyplot

INDEXES = (("e_max_um", "e_M (um)"), ("l2_e_um", "L2[e] (um)"), ("l2_u_v", "L2[u] (V)"), ("c_u", "c_u"))


def _num(text: str) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def _file_name(param: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", param) + ".png"


def _positions(values: list[str]) -> tuple[np.ndarray, list[str] | None]:
    """Numbers as they are; other values (strings, booleans) as categories 0, 1, ..."""
    nums = np.array([_num(v) for v in values])
    if np.all(np.isfinite(nums)):
        return nums, None
    cats = sorted(set(values))
    return np.array([cats.index(v) for v in values], float), cats


def draw(plan, rows: list[dict], out: Path) -> list[Path]:
    """The figures of ``rows`` (results.csv's rows as text) under ``out/figures``; returns their paths."""
    if not rows:
        return []
    plt = _pyplot()
    folder = out / "figures"
    folder.mkdir(exist_ok=True)
    written = []
    controllers = sorted({r["controller"] for r in rows})
    lines = len(plan.grid_names) == 1 and not plan.sampled and not plan.multi_set
    for param in (p.name for p in plan.params):
        x_all, cats = _positions([r[param] for r in rows])
        fig, axes = plt.subplots(2, 2, figsize=(9, 6.2), sharex=True)
        for ax, (key, label) in zip(axes.flat, INDEXES):
            for c in controllers:
                sel = [i for i, r in enumerate(rows) if r["controller"] == c]
                x = x_all[sel]
                order = np.argsort(x, kind="stable")
                stable = np.array([rows[i]["stable"] == "true" for i in sel])[order]
                for axis, style in (("x", "-"), ("y", "--")):
                    y = np.array([_num(rows[i][f"{axis}_{key}"]) for i in sel])[order]
                    xs = x[order]
                    if lines:
                        h = ax.plot(xs, np.where(stable, y, np.nan), style, marker="o", ms=3, lw=1,
                                    label=f"{c} {axis}")[0]
                        ax.plot(xs[~stable], y[~stable], "x", color=h.get_color(), ms=7)
                    else:
                        h = ax.plot(xs[stable], y[stable], "o" if axis == "x" else "^", ms=2.5, alpha=0.6,
                                    label=f"{c} {axis}")[0]
                        ax.plot(xs[~stable], y[~stable], "x", color=h.get_color(), ms=5, alpha=0.8)
            ax.set_ylabel(label)
            if key in ("e_max_um", "l2_e_um"):
                ax.set_yscale("log")
            ax.grid(True, alpha=0.3)
        for ax in axes[1]:
            ax.set_xlabel(param)
            if cats:
                ax.set_xticks(range(len(cats)), cats)
        axes[0, 0].legend(fontsize=7, ncol=2)
        fig.suptitle(f"{plan.name}: indexes against {param} (x: not stable)", fontsize=10)
        fig.tight_layout()
        path = folder / _file_name(param)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    if len(plan.grid_names) == 2 and not plan.sampled:
        written.append(_heat_map(plt, plan, rows, controllers, folder))
    return written


def _heat_map(plt, plan, rows, controllers, folder: Path) -> Path:
    """max(e_xM, e_yM) over the two grid parameters, one panel per controller; not stable: hatched."""
    a, b = plan.grid_names
    va = sorted({r[a] for r in rows}, key=lambda v: (_num(v), v))
    vb = sorted({r[b] for r in rows}, key=lambda v: (_num(v), v))
    fig, axes = plt.subplots(1, len(controllers), figsize=(4.6 * len(controllers), 4.0), squeeze=False)
    for ax, c in zip(axes[0], controllers):
        grid = np.full((len(vb), len(va)), np.nan)
        bad = np.zeros_like(grid, bool)
        for r in rows:
            if r["controller"] == c:
                i, j = vb.index(r[b]), va.index(r[a])
                grid[i, j] = max(_num(r["x_e_max_um"]), _num(r["y_e_max_um"]))
                bad[i, j] = r["stable"] != "true"
        shown = np.where(bad, np.nan, grid)
        finite = shown[np.isfinite(shown)]
        from matplotlib.colors import LogNorm

        norm = LogNorm(finite.min(), finite.max()) if finite.size and finite.min() > 0 else None
        im = ax.imshow(shown, origin="lower", aspect="auto", norm=norm, cmap="viridis")
        for i, j in zip(*np.nonzero(bad)):
            ax.text(j, i, "x", ha="center", va="center", color="red", fontsize=12)
        for i in range(len(vb)):
            for j in range(len(va)):
                if np.isfinite(shown[i, j]):
                    ax.text(j, i, f"{shown[i, j]:.3g}", ha="center", va="center", color="white", fontsize=7)
        ax.set_xticks(range(len(va)), va, rotation=45, fontsize=7)
        ax.set_yticks(range(len(vb)), vb, fontsize=7)
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        ax.set_title(f"{c}: max e_M (um); x not stable", fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.tight_layout()
    path = folder / "heatmap_e_max.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
