"""Counterbalancing: the Williams design (a Latin square balanced for first-order carry-over)."""
from __future__ import annotations

__all__ = ["williams_design", "carryover_counts"]


def williams_design(n: int) -> list:
    """Condition orders of the Williams design for ``n`` conditions (0..n−1).

    For even n, n sequences; for odd n, 2n (the square and its mirror), so every condition
    precedes every other equally often. For n = 3 these are the 6 permutations.

    Examples
    --------
    >>> williams_design(3)
    [[0, 1, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0], [0, 2, 1], [1, 0, 2]]
    >>> len(williams_design(4))
    4
    """
    if not isinstance(n, int) or n < 2:
        raise ValueError(f"n: expected an integer ≥ 2, got {n!r}")
    first, lo, hi = [0], 1, n - 1
    while len(first) < n:
        first.append(lo)
        lo += 1
        if len(first) < n:
            first.append(hi)
            hi -= 1
    square = [[(c + r) % n for c in first] for r in range(n)]
    if n % 2 == 0:
        return square
    return square + [list(reversed(row)) for row in square]


def carryover_counts(sequences) -> dict:
    """How often each ordered pair (a, b) appears with b directly after a."""
    counts = {}
    for seq in sequences:
        for a, b in zip(seq, seq[1:]):
            counts[(a, b)] = counts.get((a, b), 0) + 1
    return counts
