"""LISC's sampled integrator (issue 21 §2) and the task design (§1)."""
import dataclasses

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from controllers import DesignError, LISCController, PAPER_PARAMS, discretize, system_matrices
from controllers.lisc import LISC_UPDATES, lisc_sampled
from controllers.lisc_task import (DesignCohort, K_LI_to_static, MAX_RADIUS, design_lisc_task,
                                   policy_inversion, stability_radii, static_to_K_LI)
from controllers.pipeline import ControllerSet

DT = 0.04


@pytest.mark.parametrize("update", LISC_UPDATES)
def test_runtime_and_design_use_one_sampled_integrator(paper_design, rng, update):
    """The runtime controller and the sampled model the designs and the virtual subjects use
    (lisc_sampled) give the same u_a, tick for tick, for either form."""
    cs = paper_design.controllers
    sys_ = system_matrices(PAPER_PARAMS)
    d = discretize(sys_.A, sys_.B, DT)
    M, N = lisc_sampled(d, cs.K_LI, cs.Xi_a, cs.Xi_h, DT, update=update)
    ctrl = LISCController(cs.K_LI, cs.Xi_a, cs.Xi_h, update=update)
    x = rng.normal(size=4) * 0.3
    z = np.concatenate([x, [0.0]])
    Bda, Bdh = d.Bd[:, 0], d.Bd[:, 1:]
    for _ in range(200):
        u_h = rng.normal(size=2) * 0.2
        u_a = ctrl.step(x[2:4], u_h, DT)
        x = d.Ad @ x + Bda * u_a + Bdh @ u_h          # the plant under the runtime's u_a
        z = M @ z + N @ u_h                           # the design's model of the same loop
        np.testing.assert_allclose(z[:4], x, rtol=1e-12, atol=1e-12)


def test_lag_free_acts_on_this_ticks_sample(paper_design):
    cs = paper_design.controllers
    lag = LISCController(cs.K_LI, cs.Xi_a, cs.Xi_h, update="lagged")
    now = LISCController(cs.K_LI, cs.Xi_a, cs.Xi_h, update="lag-free")
    # a human input at tick 0: the lagged form answers a tick later, the lag-free at once
    assert lag.step((0.0, 0.0), (0.5, 0.0), DT) == 0.0
    first = now.step((0.0, 0.0), (0.5, 0.0), DT)
    assert first != 0.0 and first == pytest.approx(lag.step((0.0, 0.0), (0.0, 0.0), DT))
    with pytest.raises(ValueError, match="update"):
        LISCController(cs.K_LI, cs.Xi_a, cs.Xi_h, update="euler")


def test_controller_set_records_its_integrator(paper_design):
    d = paper_design.controllers.to_dict()
    assert d["lisc_update"] == "lagged"
    old = {k: v for k, v in d.items() if k not in ("lisc_update", "lisc_note")}
    assert ControllerSet.from_dict(old).lisc_update == "lagged"      # files before issue 21
    assert ControllerSet.from_dict({**d, "lisc_update": "lag-free"}).lisc_update == "lag-free"
    with pytest.raises(ValueError, match="lisc_update"):
        ControllerSet.from_dict({**d, "lisc_update": "backward"})


def test_static_coordinates_round_trip(paper_design, rng):
    cs = paper_design.controllers
    for _ in range(5):
        k_s, g_v, g_h = float(rng.uniform(1, 100)), rng.normal(size=2), rng.normal(size=2)
        K = static_to_K_LI(k_s, g_v, g_h, cs.Xi_a, cs.Xi_h)
        k2, gv2, gh2 = K_LI_to_static(K, cs.Xi_a, cs.Xi_h)
        np.testing.assert_allclose([k2, *gv2, *gh2], [k_s, *g_v, *g_h], rtol=1e-10)


def test_policy_inversion_reads_fisc_back_from_the_nash_human(paper_design, rng):
    """With u_h = −K_h x, the static law u_a* = g_v·x_v + g_h·u_h is −K_FI x for every x."""
    f = paper_design.fisc
    g_v, g_h = policy_inversion(f.K_a, f.K_h)
    for _ in range(10):
        x = rng.normal(size=4)
        u_h = -f.K_h @ x
        assert g_v @ x[2:] + g_h @ u_h == pytest.approx(float((-f.K_a @ x)[0]), rel=1e-10)


SMALL = DesignCohort(size=2, duration_s=30.0)


@pytest.fixture(scope="module")
def small_designs(paper_design):
    base = paper_design.controllers
    out = {}
    for n in (1, 2):
        with threadpool_limits(limits=n, user_api="blas"):
            out[n] = design_lisc_task(PAPER_PARAMS, base, cohort=SMALL)
    return out


def test_task_design_is_deterministic_on_1_and_2_blas_threads(small_designs):
    """Issue 21 §1: deterministic to 1e-6. K_LI's entries are k_s times the static gains
    (k_s at its 500/s bound), so the design's own coordinates are compared absolutely and
    K_LI relatively to its largest entry."""
    a, b = small_designs[1], small_designs[2]
    np.testing.assert_allclose(np.r_[a.g_v, a.g_h], np.r_[b.g_v, b.g_h], rtol=0, atol=1e-6)
    assert abs(a.k_s - b.k_s) <= 1e-6 * a.k_s
    assert np.abs(a.K_LI - b.K_LI).max() <= 1e-6 * np.abs(a.K_LI).max()
    assert abs(a.objective - b.objective) <= 1e-9


def test_task_design_meets_its_constraints(small_designs):
    t = small_designs[1]
    assert t.converged and t.update == "lag-free"
    assert t.dv_ratio <= 1.01
    assert max(t.radius_design_human, t.radius_best_response) <= MAX_RADIUS
    assert t.rmse_dm["LISC"] < t.rmse_dm["NC"]
    assert t.share_design == pytest.approx(
        (t.rmse_dm["NC"] - t.rmse_dm["LISC"]) / (t.rmse_dm["NC"] - t.rmse_dm["FISC"]))


def test_task_design_radii_are_the_sampled_loops(small_designs, paper_design):
    t = small_designs[1]
    cs = dataclasses.replace(paper_design.controllers, K_LI=t.K_LI, lisc_update=t.update)
    assert stability_radii(cs, PAPER_PARAMS, dt=DT) == pytest.approx(
        (t.radius_design_human, t.radius_best_response))


def test_task_design_that_does_not_converge_raises(paper_design):
    with pytest.raises(DesignError, match="did not converge"):
        design_lisc_task(PAPER_PARAMS, paper_design.controllers,
                         cohort=DesignCohort(size=1, duration_s=10.0), maxiter=1)


@pytest.mark.parametrize("kw,match", [({"size": 0}, "size"), ({"courses": ("zigzag",)}, "courses"),
                                      ({"deadzone": 1.0}, "deadzone"),
                                      ({"duration_s": -1.0}, "duration")])
def test_design_cohort_is_validated(kw, match):
    with pytest.raises(ValueError, match=match):
        DesignCohort(**kw)
