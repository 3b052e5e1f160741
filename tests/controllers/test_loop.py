"""References, plant step, runtime controllers and the closed-loop tick (issue 3)."""
import dataclasses

import numpy as np
import pytest

from controllers import published_controller_set
from controllers.human_input import HeldInput, InputMap
from controllers.loop import COLUMNS, ClosedLoop, rmse
from controllers.plant import Plant, poses
from controllers.references import TrackConfig, make_track
from controllers.runtime import (FullMeasurement, VehicleMeasurement, make_controller,
                                 measure)


@pytest.mark.parametrize("kind", ["step", "v"])
def test_track_is_fixed_per_type_and_about_100_s(kind):
    a, b = make_track(TrackConfig(kind=kind)), make_track(TrackConfig(kind=kind))
    np.testing.assert_array_equal(a.r_m, b.r_m)
    np.testing.assert_array_equal(a.kappa, b.kappa)
    assert a.n_ticks == 2500  # 100 s at 25 Hz (paper: M ≈ 2490)
    assert np.abs(a.kappa).max() <= 0.008 + 1e-12  # gentle curves
    other = make_track(TrackConfig(kind=kind, seed=5))
    assert not np.array_equal(other.r_m, a.r_m)


def test_step_track_jumps_and_v_track_is_continuous():
    step = make_track(TrackConfig(kind="step"))
    v = make_track(TrackConfig(kind="v"))
    assert np.abs(np.diff(step.r_m)).max() >= 0.3  # sudden steps
    # V: piecewise linear, the largest change per tick bounded by peak/half-length·dt
    assert np.abs(np.diff(v.r_m)).max() <= 1.0 / 3.0 * 0.04 + 1e-9
    assert np.abs(v.r_m).max() >= 0.5


def test_red_line_step_makes_d_m_jump():
    plant = Plant.make()
    x0 = np.zeros(4)
    x1 = plant.step(x0, 0.0, (0.0, 0.0), dr_m=0.5)
    assert x1[0] == pytest.approx(-0.5)
    np.testing.assert_array_equal(x0, np.zeros(4))  # pure: the input is not modified


def test_curvature_acts_like_steering():
    plant = Plant.make()
    a = plant.step(np.zeros(4), 0.0, (0.0, 0.0), kappa=0.01)
    b = plant.step(np.zeros(4), -0.01, (0.0, 0.0))
    np.testing.assert_allclose(a, b)


def test_lisc_and_nc_see_only_the_vehicle():
    cs = published_controller_set()
    assert make_controller("LISC", cs).needs == "vehicle"
    assert make_controller("NC", cs).needs == "vehicle"
    assert make_controller("FISC", cs).needs == "full"
    m = measure("vehicle", [1.0, 2.0, 3.0, 4.0])
    assert isinstance(m, VehicleMeasurement) and (m.d_v, m.d_theta) == (3.0, 4.0)
    assert {f.name for f in dataclasses.fields(m)} == {"d_v", "d_theta"}
    with pytest.raises(AttributeError):
        m.x  # noqa: B018
    assert isinstance(measure("full", [1, 2, 3, 4]), FullMeasurement)


def test_lisc_output_independent_of_manipulator_states():
    # Two runs that differ only in d_m, dα: LISC's u_a must not differ.
    cs = published_controller_set()
    outs = []
    for x in ([0.5, 0.3, 0.1, 0.02], [-0.7, 0.0, 0.1, 0.02]):
        c = make_controller("LISC", cs)
        outs.append([c.step(measure(c.needs, x), (0.1, -0.2), 0.04) for _ in range(5)])
    assert outs[0] == outs[1]


def test_input_map_deadzone_and_rates():
    im = InputMap(max_rate_a=0.8, max_rate_alpha=0.5, deadzone=0.1)
    assert im.to_rates((0.05, -0.09)) == (0.0, 0.0)
    assert im.to_rates((1.0, -1.0)) == (0.8, -0.5)
    assert im.to_rates((3.0, -7.0)) == (0.8, -0.5)  # clipped
    assert im.to_rates((0.55, 0.0))[0] == pytest.approx(0.4)
    for r in [(0.3, -0.2), (-0.79, 0.01)]:
        np.testing.assert_allclose(im.to_rates(im.to_axes(r)), r, atol=1e-12)
    with pytest.raises(ValueError, match="deadzone"):
        InputMap(deadzone=1.0)


def test_held_input_goes_stale_after_200_ms():
    h = HeldInput()
    assert h.read(0.0) == ((0.0, 0.0), True)
    h.set((0.5, -0.5), 1.0)
    assert h.read(1.19) == ((0.5, -0.5), False)
    assert h.read(1.21) == ((0.0, 0.0), True)


def test_stale_input_is_recorded_as_zero_and_flagged():
    cs = published_controller_set()
    track = make_track(TrackConfig(kind="step", duration=1.0))
    loop = ClosedLoop(track, make_controller("NC", cs), Plant.make())
    row = loop.tick((1.0, 1.0), stale=True)
    c = {n: i for i, n in enumerate(COLUMNS)}
    assert row[c["stale"]] == 1.0 and row[c["axis_0"]] == 0.0 and row[c["uh_a"]] == 0.0
    with pytest.raises(ValueError):
        loop.tick((float("nan"), 0.0))


def test_rmse_and_run_end():
    assert rmse([3.0, -4.0]) == pytest.approx(np.sqrt(12.5))
    cs = published_controller_set()
    track = make_track(TrackConfig(kind="v", duration=0.2))
    loop = ClosedLoop(track, make_controller("FISC", cs), Plant.make())
    for _ in range(track.n_ticks):
        loop.tick()
    assert loop.done
    with pytest.raises(RuntimeError):
        loop.tick()


def test_poses_follow_the_errors():
    track = make_track(TrackConfig(kind="step", duration=2.0))
    p0 = poses(track, 0, [0, 0, 0, 0])
    p1 = poses(track, 0, [0.3, 0, 0.2, 0])
    # Straight road at k = 0, heading 0: "left" is +y.
    assert p1.vehicle_xy[1] - p0.vehicle_xy[1] == pytest.approx(0.2)
    # d_m > 0 is outward: the tip is right (−y) of the red line.
    assert p1.tip_xy[1] - p0.tip_xy[1] == pytest.approx(-0.3)
    assert p0.tip_xy[1] == pytest.approx(-track.config.nominal_reach)


def test_extending_the_arm_moves_the_tip_right():
    """Axis 0 right → ȧ > 0 → d_m grows → the tip moves right in the world."""
    cs = published_controller_set()
    track = make_track(TrackConfig(kind="step", duration=2.0))
    loop = ClosedLoop(track, make_controller("NC", cs), Plant.make())
    for _ in range(10):
        loop.tick((1.0, 0.0))
    assert loop.column("uh_a")[0] == pytest.approx(0.8)
    y = [poses(track, k, loop.samples[k, 3:7]).tip_xy[1] for k in range(10)]
    assert all(b < a for a, b in zip(y[1:], y[2:]))


@pytest.mark.parametrize("condition", ["NC", "FISC", "LISC"])
def test_a_replayed_record_leaves_the_loop_where_the_record_ended(condition):
    """A run resumed on another worker (issue 23 §4) continues exactly as the one cut off
    would have: the replay of its first 300 samples gives the same state, the same
    controller state (LISC's integral of u_a) and the same next 200 samples, bit for bit."""
    cs = published_controller_set()
    track = make_track(TrackConfig(kind="step"))
    rng = np.random.default_rng(4)
    axes = rng.uniform(-1, 1, size=(500, 2))
    first = ClosedLoop(track, make_controller(condition, cs), Plant.make())
    for i, a in enumerate(axes):
        first.tick(a, stale=i % 37 == 0, paused=i == 120, lateness=0.001 * (i % 5),
                   view=i % 2)
    again = ClosedLoop(track, make_controller(condition, cs), Plant.make())
    assert again.replay(first.samples[:300]) == 300
    for i, a in enumerate(axes[300:], start=300):
        again.tick(a, stale=i % 37 == 0, paused=i == 120, lateness=0.001 * (i % 5),
                   view=i % 2)
    np.testing.assert_array_equal(again.samples[:500], first.samples[:500])


def test_a_record_that_does_not_replay_is_refused():
    from controllers.loop import ReplayMismatch
    cs = published_controller_set()
    track = make_track(TrackConfig(kind="step"))
    loop = ClosedLoop(track, make_controller("LISC", cs), Plant.make())
    for _ in range(50):
        loop.tick((0.4, -0.3))
    bad = loop.samples[:50].copy()
    bad[30, COLUMNS.index("d_m")] += 1e-6       # a sample another controller would record
    with pytest.raises(ReplayMismatch, match="k = 30 differs"):
        ClosedLoop(track, make_controller("LISC", cs), Plant.make()).replay(bad)
    gap = np.delete(loop.samples[:50], 20, axis=0)   # a lost sample in the middle
    with pytest.raises(ReplayMismatch, match="row 20 records k = 21"):
        ClosedLoop(track, make_controller("LISC", cs), Plant.make()).replay(gap)
