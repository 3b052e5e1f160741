"""Allocation: which condition order, course order and labels each subject gets.

Subjects fill *slots* in enrolment order; a drop-out (a withdrawn subject) frees their slot
and the next enrolled subject takes the lowest free one, so their sequence is reused. Slots
come in blocks of the Williams design's 6 sequences; within each block the sequences are
in a random order (permuted blocks, drawn from the study seed and the block number), so
any complete block balances positions and first-order carry-over, and the next sequence
cannot be guessed from the last. The course order within each condition is counterbalanced
the same way: within a block of 6 slots each order of the courses occurs equally often in
each condition (in a random arrangement per block and condition). The neutral labels are
drawn per subject. Every draw is from ``numpy.random.default_rng`` with the seed and the
slot or enrolment index, so the allocation is reproducible and recorded with the subject.

The one path for ``lisc serve`` and ``lisc pilot`` alike: :func:`allocate`.
"""
from __future__ import annotations

import itertools

import numpy as np

from study.protocol.blinding import assign_labels
from study.protocol.latin_square import carryover_counts, williams_design

__all__ = ["allocate", "next_slot", "block_order", "balance"]

_BLOCK = 7919        # stream tags that keep the draws apart
_TRACKS = 104729


def block_order(seed: int, block: int, n_sequences: int) -> list:
    """The order of the design's sequences in one block of slots (a permutation)."""
    rng = np.random.default_rng([int(seed), _BLOCK, int(block)])
    return [int(i) for i in rng.permutation(n_sequences)]


def _track_orders(seed: int, block: int, ci: int, trajectories, n_slots: int) -> list:
    """Per position of a block: the index of the course order (permutations of
    ``trajectories``) condition ``ci`` uses; each order equally often when the block size
    is a multiple of their number."""
    perms = list(itertools.permutations(trajectories))
    pattern = [i % len(perms) for i in range(n_slots)]
    rng = np.random.default_rng([int(seed), _TRACKS, int(block), int(ci)])
    return [int(pattern[i]) for i in rng.permutation(n_slots)]


def allocate(config, slot: int, idx: int) -> tuple[int, list, dict, dict]:
    """``(sequence_index, order, labels, trajectories)`` of the subject in ``slot``
    (enrolment index ``idx``, which seeds the labels)."""
    conds = list(config.conditions)
    trajs = list(config.trajectories)
    seqs = williams_design(len(conds))
    block, pos = divmod(int(slot), len(seqs))
    seq = block_order(config.seed, block, len(seqs))[pos]
    order = [conds[j] for j in seqs[seq]]
    labels = assign_labels(conds, np.random.default_rng([int(config.seed), int(idx)]))
    perms = list(itertools.permutations(trajs))
    courses = {c: [str(t) for t in perms[_track_orders(config.seed, block, ci, trajs,
                                                       len(seqs))[pos]]]
               for ci, c in enumerate(conds)}
    return seq, order, labels, courses


def next_slot(taken) -> int:
    """The lowest slot no active subject holds (a drop-out's slot is reused first)."""
    taken = set(taken)
    s = 0
    while s in taken:
        s += 1
    return s


def balance(orders, conditions, trajectories=None) -> dict:
    """What the analysed subjects' allocation achieves, from their actual orders.

    ``orders``: each subject's condition order; ``trajectories`` (optional): each subject's
    ``{condition: course order}``. Balanced means every condition equally often in every
    period and every ordered pair equally often as first-order carry-over (and, with the
    courses, each course order equally often within each condition).
    """
    conds = list(conditions)
    pos = {c: [0] * len(conds) for c in conds}
    for o in orders:
        for p, c in enumerate(o):
            pos[c][p] += 1
    carry = carryover_counts([list(o) for o in orders])
    pairs = {f"{a}→{b}": carry.get((a, b), 0) for a in conds for b in conds if a != b}
    pos_ok = len({v for row in pos.values() for v in row}) <= 1
    carry_ok = len(set(pairs.values())) <= 1
    out = {"n": len(orders), "positions": pos, "carryover": pairs,
           "positions_balanced": pos_ok, "carryover_balanced": carry_ok}
    if trajectories is not None:
        counts = {}
        for t in trajectories:
            for c in conds:
                if c not in counts:    # every possible order, seen or not
                    counts[c] = {" → ".join(p): 0 for p in itertools.permutations(t.get(c, []))}
                counts[c][" → ".join(t.get(c, []))] += 1
        tr_ok = all(len(set(v.values())) <= 1 and len(v) > 0 for v in counts.values()) \
            if counts else True
        out.update(course_orders=counts, courses_balanced=tr_ok)
    out["balanced"] = bool(pos_ok and carry_ok and out.get("courses_balanced", True)
                           and len(orders) > 0)
    return out
