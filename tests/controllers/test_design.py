"""FISC, LISC and the whole pipeline at the paper set."""
import numpy as np
import pytest

from controllers import (DesignError, LISCController, LISCTarget, PUBLISHED, design_lisc,
                         extended_system, global_cost, lisc_closed_loop, lisc_mismatch,
                         system_matrices, vm_game_nash)
from controllers.lisc import lisc_mismatch_sampled
from controllers.game import GlobalCost, published_fi_nash


def test_global_cost_closed_form():
    # Scalar: ẋ = −x, u = −k x with Q_g = q, R_g = r → P_g = (q + r k²)/2, J_g = P_g/2.
    cost = GlobalCost(Q=np.array([[3.0]]), R=np.array([[2.0]]))
    J = global_cost(np.array([[-1.0]]), np.array([[0.5]]), cost)
    assert J == pytest.approx(0.5 * (3.0 + 2.0 * 0.25) / 2)
    Jx = global_cost(np.array([[-1.0]]), np.array([[0.5]]), cost, x0=[2.0], tau=np.inf)
    assert Jx == pytest.approx(4 * J)


def test_fisc_improves_global_cost(paper_design):
    f = paper_design.fisc
    assert f.J_g < f.J_g0
    m = system_matrices()
    nash = published_fi_nash(m)
    # Our optimum is at least as good as the printed Q_a_FI under the same J_g.
    assert f.J_g <= global_cost(nash.A_cl, np.vstack(nash.K)) + 1e-9
    Acl = m.A - m.B_a @ f.K_a - m.B_h @ f.K_h
    assert np.linalg.eigvals(Acl).real.max() < 0
    lo = np.array([b[0] for b in __import__("controllers.fisc", fromlist=["x"]).THETA_BOUNDS])
    assert np.all(f.theta >= lo - 1e-12)


def test_fisc_is_stationary(paper_design):
    # A local minimum: small moves of θ inside the bounds do not decrease J_g.
    m = system_matrices()
    from controllers.game import automation_weights
    f = paper_design.fisc
    for i in range(4):
        for s in (+1, -1):
            th = f.theta.copy()
            th[i] = max(th[i] * (1 + s * 0.05), 0.0)
            Qa, Raa, Rah = automation_weights(th)
            n = vm_game_nash(m, Qa, Raa, Rah)
            assert global_cost(n.A_cl, np.vstack(n.K)) >= f.J_g - 1e-6


def test_extended_system_has_two_uncontrollable_modes():
    m = system_matrices()
    Ae, Be = extended_system(m, PUBLISHED.Xi_a)
    ctrb = np.hstack([np.linalg.matrix_power(Ae, k) @ Be for k in range(5)])
    assert np.linalg.matrix_rank(ctrb) == 3


def test_designed_lisc_is_stable_and_close_to_fisc(paper_design):
    li = paper_design.lisc
    assert li.converged and li.closed_loop_eigs.real.max() < 0
    assert np.abs(np.exp(li.sampled_eigs * li.dt)).max() < 1      # the 25 Hz loop too
    # Measured at the paper set: 0.624 on the 25 Hz loops, 0.540 continuous. The published
    # K_LI and Ξ, with the Nash pair of the printed Q_a_FI, give 0.826 and 0.84.
    assert li.mismatch < 0.7 and li.mismatch_continuous < 0.6
    m = system_matrices()
    nash = published_fi_nash(m)
    published = _published_target(nash)
    pub, _ = lisc_mismatch(m, PUBLISHED.K_LI, published)
    pub_s, _ = lisc_mismatch_sampled(m, PUBLISHED.K_LI, published)
    assert pub > li.mismatch_continuous and pub_s > li.mismatch
    # every start reached the same optimum (no local minimum taken for the design)
    assert max(li.starts) - min(li.starts) < 1e-9


def _published_target(nash):
    """The FI Nash pair of the printed game read through the printed Ξ."""
    return LISCTarget(K_FI=nash.K[0], K_h=nash.K[1], Xi_a=PUBLISHED.Xi_a, Xi_h=PUBLISHED.Xi_h)


def test_lisc_target_checks_its_shapes():
    nash = published_fi_nash(system_matrices())
    with pytest.raises(ValueError, match="Xi_h: expected shape"):
        LISCTarget(K_FI=nash.K[0], K_h=nash.K[1], Xi_a=PUBLISHED.Xi_a, Xi_h=np.eye(3))
    with pytest.raises(ValueError, match="K_FI: contains non-finite"):
        LISCTarget(K_FI=np.full((1, 4), np.nan), K_h=nash.K[1], Xi_a=PUBLISHED.Xi_a,
                   Xi_h=PUBLISHED.Xi_h)


def test_lisc_design_is_the_same_across_runs_and_blas_threads():
    """The same inputs give the same K_LI to 1e-6 in two runs, one on one BLAS thread and
    one on two."""
    from threadpoolctl import threadpool_limits
    m = system_matrices()
    nash = published_fi_nash(m)
    args = (m, _published_target(nash))
    out = []
    for threads in (1, 2):
        with threadpool_limits(limits=threads, user_api="blas"):
            out.append(design_lisc(*args).K_LI)
    for K in out[1:]:
        np.testing.assert_allclose(K, out[0], rtol=0, atol=1e-6)


def test_lisc_design_raises_when_the_optimiser_does_not_converge():
    m = system_matrices()
    nash = published_fi_nash(m)
    with pytest.raises(DesignError, match="did not converge"):
        design_lisc(m, _published_target(nash), maxiter=3)


def test_sampled_mismatch_tends_to_the_continuous_one():
    """The 25 Hz figure is the runtime's loop: as dt → 0 it tends to the continuous one."""
    m = system_matrices()
    nash = published_fi_nash(m)
    args = (m, PUBLISHED.K_LI, _published_target(nash))
    cont, _ = lisc_mismatch(*args)
    fine, _ = lisc_mismatch_sampled(*args, dt=1e-3)
    coarse, _ = lisc_mismatch_sampled(*args, dt=0.04)
    assert abs(fine - cont) < 0.01 * cont
    assert abs(coarse - cont) > 0.05 * cont   # at 25 Hz the difference is real (k·dt ≈ 0.8)


def _runtime_vs_continuous(c, dt, T=5.0):
    import scipy.linalg
    from controllers import discretize
    m = system_matrices()
    ctrl = LISCController(c.K_LI, c.Xi_a, c.Xi_h)
    disc = discretize(m.A, m.B, dt)
    x = np.array([0.3, 0.0, 0.0, 0.0])
    A_li = lisc_closed_loop(m, c.K_LI, c.K_h, c.Xi_a, c.Xi_h)
    Phi = scipy.linalg.expm(A_li * dt)
    z = np.concatenate([x, [0.0]])
    err, peak = 0.0, 0.0
    for _ in range(int(round(T / dt))):
        uh = -c.K_h @ x
        ua = ctrl.step(x[[2, 3]], uh, dt)
        err, peak = max(err, abs(ua - z[4])), max(peak, abs(z[4]))
        x = disc.Ad @ x + disc.Bd @ np.concatenate([[ua], uh])
        z = Phi @ z
    return err / peak


@pytest.mark.parametrize("which", ["designed", "published"])
def test_lisc_runtime_matches_continuous_closed_loop(paper_design, which):
    """The sampled runtime controller against the continuous LISC loop (human u_h = −K_h x).

    The gap is the sampled-data error, O(dt): at 25 Hz it is stated as < 25 % of the peak
    |u_a| (measured 19 % designed, 15 % published, from a 0.3 m d_m step); at dt = 4 ms it
    must be < 3 %, which shows the runtime converges to the continuous design.
    """
    from controllers import published_controller_set
    c = paper_design.controllers if which == "designed" else published_controller_set()
    e25 = _runtime_vs_continuous(c, 0.04)
    e250 = _runtime_vs_continuous(c, 0.004)
    assert e25 < 0.25
    assert e250 < 0.03
    assert e250 < e25 / 5


def test_lisc_controller_interface_has_no_manipulator_states():
    c = LISCController(PUBLISHED.K_LI, PUBLISHED.Xi_a, PUBLISHED.Xi_h)
    assert c.step([0.0, 0.0], [0.0, 0.0], 0.04) == 0.0  # u_a(0) = 0
    u1 = c.step([0.1, 0.0], [0.0, 0.0], 0.04)
    assert u1 == 0.0  # the integrator: the first non-zero u_a appears one tick later
    ks = 30.50 - 29.01 * 0.470 - 22.31 * (-0.127)
    expected = -(1 - np.exp(-ks * 0.04)) / ks * 11.11 * 0.1
    assert c.step([0.1, 0.0], [0.0, 0.0], 0.04) == pytest.approx(expected, rel=1e-12)


def test_design_json_round_trip(paper_design):
    import json
    from controllers import ControllerSet
    d = json.loads(json.dumps(paper_design.to_dict()))
    cs = ControllerSet.from_dict(d["controllers"])
    np.testing.assert_allclose(cs.K_LI, paper_design.lisc.K_LI)
    assert cs.source == "designed"
    with pytest.raises(ValueError, match="K_LI"):
        ControllerSet.from_dict({**d["controllers"], "K_LI": [[1, 2]]})


def test_fisc_finishes_on_the_branch_the_sqp_followed(paper_design):
    """Issue 13 §5: the final Nash solve is warm-started from the SQP's best point, so the
    reported gain is the equilibrium the SQP optimised (a warm solve from it is a fixed
    point) and its J_g is the SQP's optimum, below the start's."""
    f = paper_design.fisc
    m = system_matrices()
    again = vm_game_nash(m, f.Q_a, f.R_aa, f.R_ah, K0=[f.K_a, f.K_h])
    np.testing.assert_allclose(again.K[0], f.K_a, atol=1e-8)
    assert f.J_g < f.J_g0
