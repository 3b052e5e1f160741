"""The parts a live run is made of (issue 25 §3), each the one owner of its state: the
pauses, the input gate, the view; and the tick groups, which keep their membership to
themselves instead of writing it into the run."""
import asyncio
import time

import pytest

from app.live import InputGate, Pauses, RunView, TickGroups


def test_pauses_count_time_only_for_timed_reasons_and_clear_on_the_last():
    p = Pauses()
    assert not p and p.total_s() == 0.0
    assert p.add("viewer", timed=False) is True       # waiting for the view: not paused
    assert p.add("socket") is False                   # not a new pause
    assert p.total_s() == 0.0
    assert p.discard("viewer") is False and p.discard("nothing") is False
    assert p.discard("socket") is True and not p
    p.resumed(10.0)
    assert p.total_s() == 0.0
    p.add("input")
    time.sleep(0.05)
    assert p.total_s() >= 0.05                       # the current pause counts as it goes
    assert p.discard("input") is True
    p.resumed(time.perf_counter())
    total = p.total_s()
    assert 0.05 <= total < 1.0 and p.sorted() == []
    time.sleep(0.02)
    assert p.total_s() == total                      # not paused: the figure stands


def test_pauses_wake_the_run_only_when_every_reason_cleared():
    async def go():
        p = Pauses()
        p.add("socket")
        p.add("experimenter")
        waiter = asyncio.ensure_future(p.wait_clear())
        p.discard("socket")
        await asyncio.sleep(0)
        early = waiter.done()
        p.discard("experimenter")
        await asyncio.wait_for(waiter, 1)
        return early
    assert asyncio.run(go()) is False


def test_the_input_gate_drops_old_numbers_and_tells_silence():
    g = InputGate(timeout_s=0.3)
    g.ticking_from(100.0)
    assert not g.silent(100.2) and g.silent(100.31)
    assert g.feed((0.5, 0.0), 5, 100.3) is True
    assert g.feed((0.9, 0.9), 5, 100.31) is False      # repeated
    assert g.feed((0.9, 0.9), 4, 100.32) is False      # older
    assert g.dropped == 2 and g.held.axes == (0.5, 0.0)
    axes, stale = g.read(100.35)
    assert axes == (0.5, 0.0) and not stale and g.ack == 5
    g.new_connection()                                 # a new socket numbers from 0
    assert g.feed((0.1, 0.0), 0, 100.4) is True and g.held.axes == (0.1, 0.0)


@pytest.mark.parametrize("config_view, start, can_switch", [
    ("top", "top", False), ("chase", "chase", False), ("subject-choice", "top", True)])
def test_the_view_switches_only_where_the_subject_chooses(config_view, start, can_switch):
    v = RunView(config_view)
    assert v.mode == start and v.choice is can_switch
    other = "chase" if start == "top" else "top"
    assert v.switch(other) is can_switch
    assert v.switch("sideways") is False and v.switch(v.mode) is False
    v.draw(track=None, k=0, x=None)     # no viewer client yet: nothing to draw, no error


class _SealedRun:
    """A run the tick groups cannot write into (no attribute may be set on it)."""
    __slots__ = ("ticked",)
    ticking = True
    subject_id = 1

    def tick(self, deadline, missed, skipped):
        self.ticked += 1
        return True

    def publish(self):
        return None


def test_tick_groups_tick_a_run_without_writing_into_it():
    async def go():
        groups = TickGroups(lambda sid: None, lambda lr, exc: pytest.fail(repr(exc)),
                            dt=0.01, n_groups=2)
        lr = _SealedRun()
        lr.ticked = 0
        groups.add(lr)
        groups.add(lr)            # twice: still one membership
        await asyncio.sleep(0.1)
        groups.remove(lr)
        n = lr.ticked
        await asyncio.sleep(0.05)
        groups.cancel()
        return n, lr.ticked, sum(len(m) for m in groups.members)
    n, after, members = asyncio.run(go())
    assert 3 <= n <= 12 and after == n and members == 0


@pytest.mark.parametrize("axes", ["[NaN, 0]", "[0, Infinity]", "[-Infinity, 0]", "[1.5, 0]",
                                  "[0, -1.0000001]", "[1e308, 0]", '["0.5", 0]', "[true, 0]",
                                  "[0.1, 0.2, 0.3]", "[0.1]", "null"])
def test_the_input_message_refuses_axes_that_are_not_two_finite_numbers_in_range(axes):
    """The bounds are pydantic's (the socket's reader validates one message a subject and
    tick); what they refuse is what the Python validator before them refused."""
    from pydantic import ValidationError
    from app.routes.subject import _msg
    with pytest.raises(ValidationError):
        _msg.validate_json('{"type": "input", "axes": %s, "seq": 1}' % axes)


def test_the_input_message_takes_axes_at_and_inside_the_bounds():
    from app.routes.subject import _msg
    for axes, want in [("[-1, 1]", (-1.0, 1.0)), ("[0.25, -0.5]", (0.25, -0.5)),
                       ("[0, -0.0]", (0.0, -0.0))]:
        m = _msg.validate_json('{"type": "input", "axes": %s, "seq": 7}' % axes)
        assert m.axes == want and m.seq == 7
