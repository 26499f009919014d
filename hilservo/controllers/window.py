"""A long per-cycle sequence held a chunk at a time: the desired path, a law's reference, its feedforward.

A run of any length holds about two chunks of each (``CHUNK`` samples, 1.6 s at 0.4 ms), produced in
order as the cycle reaches them. Indexing stays by the absolute cycle ``k``, as for a list: the cycle
loop and the laws read ``r[k]`` and a controlled stop writes ahead of ``k``. Reading moves the window
on (it keeps a chunk behind the latest read); writing only extends it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

CHUNK = 4096  # samples produced at a time


class Window:
    """The samples 0..``n``-1 of a sequence, ``produce(a, b)`` giving samples ``a``..``b``-1 (called with
    contiguous ranges, in order), held from ``base`` on."""

    __slots__ = ("base", "buf", "chunk", "end", "held", "n", "produce")

    def __init__(self, produce: Callable[[int, int], Sequence[float]], n: int, chunk: int = CHUNK):
        self.produce, self.n, self.chunk = produce, n, chunk
        self.base = self.end = self.held = 0  # held: end - base
        self.buf: list = []

    @classmethod
    def of(cls, values, chunk: int = CHUNK) -> Window:
        """A window over an array-like that slices (an array, a ``Repeating``, a list)."""
        return cls(lambda a, b: values[a:b], len(values), chunk)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, k):
        try:
            i = k - self.base
        except TypeError:  # a slice
            return [self[j] for j in range(*k.indices(self.n))]
        if 0 <= i < self.held:
            return self.buf[i]
        self._cover(k)
        i = k - self.base
        drop = i - self.chunk  # keep a chunk behind the latest read
        if drop > 0:
            del self.buf[:drop]
            self.base += drop
            self.held -= drop
            i -= drop
        return self.buf[i]

    def __setitem__(self, k, value) -> None:
        if isinstance(k, slice):
            for j in range(*k.indices(self.n)):
                self[j] = value
            return
        if not self.base <= k < self.end:
            self._cover(k)
        self.buf[k - self.base] = value

    def _cover(self, k: int) -> None:
        if not 0 <= k < self.n:
            raise IndexError(f"sample {k} of {self.n}")
        if k < self.base:
            raise IndexError(f"sample {k} was dropped: the window holds {self.base}..{self.end - 1}")
        while k >= self.end:
            stop = min(self.n, self.end + self.chunk)
            part = self.produce(self.end, stop)
            self.buf.extend(part.tolist() if hasattr(part, "tolist") else part)
            self.end = stop
            self.held = stop - self.base
