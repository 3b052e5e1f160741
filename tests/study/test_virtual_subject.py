import numpy as np
import pytest

from controllers import PAPER_PARAMS, published_controller_set, system_matrices
from study.protocol.latin_square import carryover_counts, williams_design
from study.simulation.pilot import run_pilot, simulate_run
from study.simulation.virtual_subject import SubjectTraits, best_response_gain, draw_cohort
from controllers.game import published_fi_nash


@pytest.mark.parametrize("cond", ["NC", "FISC", "LISC"])
def test_best_response_stabilises_the_loop(cond):
    cs = published_controller_set()
    K = best_response_gain(cond, cs, PAPER_PARAMS)
    m = system_matrices()
    if cond == "LISC":
        assert K.shape == (2, 5)
        k = cs.K_LI.reshape(5)
        # closed loop on [x, u_a] with u_h = −K z
        A = np.zeros((5, 5))
        A[:4, :4] = m.A
        A[:4, 4:5] = m.B_a
        A[4, 2:4] = -k[:2]
        A[4, 4] = -(k[2] + k[3:] @ cs.Xi_a[:, 0])
        Bz = np.vstack([m.B_h, -(k[3:] @ cs.Xi_h).reshape(1, 2)])
        assert np.linalg.eigvals(A - Bz @ K).real.max() < 0
    else:
        Ka = np.zeros((1, 4))
        if cond == "NC":
            Ka[0, 2:] = cs.K_NC
        else:
            Ka = cs.K_FI
        assert np.linalg.eigvals(m.A - m.B_a @ Ka - m.B_h @ K).real.max() < 0


def test_fisc_best_response_to_nash_gain_is_the_nash_human():
    # Against the Nash automation gain the human's best response is the Nash K_h.
    m = system_matrices()
    nash = published_fi_nash(m)
    cs = published_controller_set()
    import dataclasses
    cs2 = dataclasses.replace(cs, K_FI=nash.K[0])
    np.testing.assert_allclose(best_response_gain("FISC", cs2, PAPER_PARAMS), nash.K[1],
                               atol=1e-8)


def test_cohort_is_seeded():
    a = draw_cohort(5, np.random.default_rng(3))
    b = draw_cohort(5, np.random.default_rng(3))
    assert a == b and len({t.seed for t in a}) == 5


def test_virtual_subject_run_is_reproducible():
    cs = published_controller_set()
    t = SubjectTraits(seed=11)
    a = simulate_run("LISC", "step", cs, PAPER_PARAMS, t, duration=10.0)
    b = simulate_run("LISC", "step", cs, PAPER_PARAMS, t, duration=10.0)
    np.testing.assert_array_equal(a.samples, b.samples)


def test_williams_design_balanced_first_order_carryover():
    seqs = williams_design(3)
    assert len(seqs) == 6 and len({tuple(s) for s in seqs}) == 6
    counts = carryover_counts(seqs)
    assert set(counts.values()) == {2} and len(counts) == 6
    for n in (4, 5, 6):
        c = carryover_counts(williams_design(n))
        assert len(set(c.values())) == 1 and len(c) == n * (n - 1)
    # each condition appears once per position in each square
    for pos in range(3):
        assert sorted(s[pos] for s in seqs) == [0, 0, 1, 1, 2, 2]


def test_pilot_12_subjects_nc_worst():
    # Issue 3: mean RMSE NC > FISC and NC > LISC, for the paper's ground-truth (LQ) human.
    # How close LISC is to FISC is reported, not tested; the calibrated cohort's figures
    # are in docs/virtual-subjects.md.
    res = run_pilot(12, published_controller_set(), PAPER_PARAMS, seed=0, cohort="lq")
    t = res.table()
    assert t["NC"]["rmse_mean"] > t["FISC"]["rmse_mean"]
    assert t["NC"]["rmse_mean"] > t["LISC"]["rmse_mean"]
    assert len(res.runs) == 12 * 6
    # every subject ran each condition on both trajectory types, with one neutral label each
    for s in range(12):
        rs = [r for r in res.runs if r.subject == s]
        assert {(r.condition, r.trajectory) for r in rs} == {
            (c, k) for c in ("NC", "FISC", "LISC") for k in ("step", "v")}
        labels = {r.condition: r.label for r in rs}
        assert sorted(labels.values()) == ["Controller A", "Controller B", "Controller C"]
        # the two runs of a condition are consecutive
        order = [r.condition for r in sorted(rs, key=lambda r: r.position)]
        assert order[0] == order[1] and order[2] == order[3] and order[4] == order[5]


@pytest.mark.parametrize("prediction,threshold,lapses", [(1.0, 0.0, 0.0), (0.5, 0.02, 0.0),
                                                         (0.7, 0.0, 20.0), (0.0, 0.02, 0.0)])
@pytest.mark.parametrize("cond", ["NC", "LISC"])
def test_the_one_step_prediction_is_the_model_stepped_over_the_delay(cond, prediction,
                                                                     threshold, lapses):
    """VirtualSubject predicts p ticks ahead in one product (M^p s + Σ M^(p−1−k) N c_k); its
    axes are those of stepping the internal model p times through the commands given since
    (the definition, written out here), to 1e-12, with a threshold and lapses on."""
    from study.simulation.virtual_subject import VirtualSubject
    cs = published_controller_set()
    tr = SubjectTraits(seed=5, delay_s=0.28, prediction=prediction, threshold_m=threshold,
                       lapse_per_min=lapses, noise_sd=0.05, noise_gain=0.1, bias=0.03)
    vs = VirtualSubject(tr, cond, cs, PAPER_PARAMS, run_index=2)
    M, N, K, d, p = vs._M, vs._N, vs.K, vs._delay, vs._predict
    assert d == 7 and p == round(prediction * d)
    rng = np.random.default_rng([tr.seed, 2])   # the subject's stream of run 2
    ref_n, cmds, seen_buf = np.zeros(2), [np.zeros(2)] * 200, []
    lapse_left, mean = 0, max(1.0, tr.lapse_s / 0.04)
    x_rng = np.random.default_rng(1)
    rested = 0
    for i in range(150):
        x, u_a = x_rng.normal(size=4) * 0.2, float(x_rng.normal() * 0.05)
        got = vs.act(x, u_a)
        z = np.r_[x, u_a] if K.shape[1] == 5 else x.copy()
        seen_buf.append(z)
        seen = seen_buf[i - d] if i >= d else np.zeros_like(z)
        for j in range(i - p, i):                   # the model, one tick at a time
            seen = M @ seen + N @ (cmds[j] if j >= 0 else np.zeros(2))
        if vs._threshold > 0:
            seen = seen.copy()
            seen[0] = np.copysign(max(abs(seen[0]) - vs._threshold, 0.0), seen[0])
        u_h = -K @ seen
        cmds[i] = u_h
        ax = np.array(vs.input_map.to_axes(u_h)) + [tr.bias, 0.0]
        ref_n = vs._rho * ref_n + (vs._noise_scale + vs._noise_gain * np.abs(ax)) * rng.standard_normal(2)
        if lapse_left <= 0 and vs._lapse_p > 0 and rng.random() < vs._lapse_p:
            lapse_left = int(rng.exponential(mean)) + 1
        if lapse_left > 0:
            lapse_left -= 1
            cmds[i] = np.zeros(2)
            want = (0.0, 0.0)
            rested += 1
        else:
            want = tuple(np.clip(ax + ref_n, -1.0, 1.0))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    assert (rested > 0) == (lapses > 0)
