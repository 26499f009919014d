"""p50, p99 and max of a stream of values in memory bounded by their distinct values (both processes'
records: the controller's timing, the drive's round trips)."""

from __future__ import annotations

import math

import numpy as np


class Quantiles:
    """p50, p99 and max of values given a block at a time, in memory bounded by the distinct values at
    the reported resolution (0.01), not by their count: each value is counted at its nearest 0.01, and
    the percentiles are NumPy's (linear between order statistics) over those; the max is exact."""

    def __init__(self) -> None:
        self.keys = np.empty(0, dtype=np.int64)  # value * 100, rounded, ascending
        self.counts = np.empty(0, dtype=np.int64)
        self.max = -math.inf

    def add(self, values) -> Quantiles:
        v = np.asarray(values, dtype=float)
        v = v[np.isfinite(v)]
        if v.size:
            self.max = max(self.max, float(v.max()))
            keys, counts = np.unique(np.rint(v * 100.0).astype(np.int64), return_counts=True)
            merged, where = np.unique(np.concatenate([self.keys, keys]), return_inverse=True)
            total = np.zeros(merged.size, dtype=np.int64)
            np.add.at(total, where, np.concatenate([self.counts, counts]))
            self.keys, self.counts = merged, total
        return self

    def _at_rank(self, rank: int) -> float:
        return float(self.keys[np.searchsorted(np.cumsum(self.counts), rank, side="right")]) / 100.0

    def report(self) -> dict:
        n = int(self.counts.sum())
        if n == 0:
            return {"p50": None, "p99": None, "max": None}
        out = {}
        for name, q in (("p50", 50.0), ("p99", 99.0)):
            pos = q / 100.0 * (n - 1)
            lo = math.floor(pos)
            a, b = self._at_rank(lo), self._at_rank(min(lo + 1, n - 1))
            out[name] = round(a + (b - a) * (pos - lo), 2)
        out["max"] = round(self.max, 2)
        return out
