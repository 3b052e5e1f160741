"""The collector's policy of a server ticking live runs (app.gc_policy, issue 23 §1): while
runs are live the survivors are frozen, so a full collection walks only what is younger;
the cycles among them are collected once no run is live."""
import gc
import weakref

import pytest

from app.gc_policy import SurvivorFreezer


class Node:
    pass


@pytest.fixture
def thawed():
    """Whatever a test freezes is thawed after it (this process is pytest's, not a server)."""
    yield
    gc.unfreeze()


def _cycle():
    a, b = Node(), Node()
    a.other, b.other = b, a
    return weakref.ref(a)


def test_survivors_are_frozen_while_runs_are_live_and_their_cycles_swept_after(thawed):
    live = [True]
    fz = SurvivorFreezer(lambda: live[0])
    plain = Node()
    gone = weakref.ref(plain)
    cycle = _cycle()
    kept = cycle()
    fz.step()                              # a run is live: everything so far is frozen
    assert fz.freezes == 1 and gc.get_freeze_count() > 0
    young = gc.get_count()[0]
    assert young < 50                      # nothing left for the collector's generations
    del plain                              # a frozen object still dies with its last name
    assert gone() is None
    del kept                               # a frozen cycle waits: no collection finds it
    gc.collect()
    assert cycle() is not None
    live[0] = False
    fz.step()                              # no run live: unfreeze, collect, freeze again
    assert cycle() is None and fz.sweeps == 1 and fz.swept >= 2
    fz.step()                              # once per quiet spell
    assert fz.sweeps == 1


def test_a_full_collection_walks_only_what_is_younger_than_the_last_freeze(thawed):
    fz = SurvivorFreezer(lambda: True)
    old = [[i] for i in range(50_000)]     # long-lived objects, as the sessions' own
    fz.step()
    young = [[i] for i in range(100)]
    seen = {}

    def watch(phase, info):
        if phase == "stop" and info["generation"] == 2:
            seen["collected"] = info["collected"]
    gc.callbacks.append(watch)
    try:
        before = len(gc.get_objects(generation=2))
        gc.collect()
    finally:
        gc.callbacks.remove(watch)
    # the oldest generation holds the young survivors only, not the 50,000 frozen lists
    assert before < 5_000 and "collected" in seen
    assert len(gc.get_objects(generation=2)) < 5_000
    del old, young


def test_a_frozen_heap_past_its_bound_is_swept_while_runs_are_live(thawed, caplog):
    fz = SurvivorFreezer(lambda: True, max_frozen=gc.get_freeze_count() + 1)
    cycle = _cycle()
    fz.step()                              # frozen: the bound is past max_frozen now
    assert cycle() is not None and fz.sweeps == 0
    fz.step()                              # counted, past it: swept although runs are live
    assert cycle() is None and fz.sweeps == 1
    assert "collecting them while runs are live" in caplog.text


def test_while_runs_are_live_the_frozen_heap_is_not_walked_and_its_bound_holds(thawed, walks):
    """The bound (the last count plus what each freeze moved) is never below the frozen
    heap's size, also when frozen objects die; no period walks the heap under it."""
    fz = SurvivorFreezer(lambda: True, max_frozen=10**9)
    assert len(walks) == 1 and fz.counts == 1          # at start-up, before any run
    kept = []
    for i in range(30):
        kept.append([[j] for j in range(1000)])         # a second's survivors
        if i % 3 == 0:
            kept.pop(0)                                 # frozen objects that die
        fz.step()
        assert fz.frozen_at_most >= gc.get_freeze_count()    # the test's own walk
    assert fz.freezes == 30 and fz.counts == 1
    assert len(walks) == 1 + 30                         # the test's own walks only


def test_a_heap_over_the_bound_after_a_collection_raises_the_bound(thawed, walks, caplog):
    """All live objects, none to sweep: without a new bound every period would walk the
    heap and sweep it again."""
    held = [[i] for i in range(20_000)]
    gc.collect()
    gc.freeze()
    fz = SurvivorFreezer(lambda: True, max_frozen=1000)
    assert fz.max_frozen >= 2 * 20_000 and "the bound is now" in caplog.text
    for _ in range(5):
        fz.step()
    assert fz.counts == 1 and fz.sweeps == 0 and len(walks) == 1
    del held
