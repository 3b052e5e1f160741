"""What the task-designed LISC is for (issue 21 §1): the share of FISC's advantage it keeps,
measured the way a pilot measures it (run_pilot: the protocol's allocation, the virtual
subjects, the 25 Hz loop), not on the design's own cohort."""
import dataclasses

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from controllers import PAPER_PARAMS
from controllers.lisc import LISC_UPDATES
from controllers.lisc_task import design_lisc_task
from controllers.lq_human import LQCohort, draw_lq_humans
from controllers.references import TrackConfig, make_track
from study.simulation.pilot import run_pilot, simulate_run
from study.simulation.virtual_subject import SubjectTraits, draw_lq_cohort


@pytest.fixture(scope="module")
def task_set(paper_design):
    """The default task design (4 LQ humans of seed 2026, the study's courses, lag-free)."""
    with threadpool_limits(limits=1, user_api="blas"):
        t = design_lisc_task(PAPER_PARAMS, paper_design.controllers)
    return t, dataclasses.replace(paper_design.controllers, K_LI=t.K_LI, lisc_update=t.update)


def _share(cs, cohort, seed):
    tab = run_pilot(16, cs, PAPER_PARAMS, seed=seed, cohort=cohort).table()
    nc, fi, li = (tab[c]["rmse_mean"] for c in ("NC", "FISC", "LISC"))
    return (nc - li) / (nc - fi)


@pytest.mark.slow
def test_task_lisc_keeps_its_share_on_the_lq_cohort(task_set):
    # target: ≥ 28 % on every seed of the LQ cohort (the bench measures seeds 0–2)
    t, cs = task_set
    assert t.converged and t.elapsed_s > 0
    assert _share(cs, "lq", 0) >= 0.28


@pytest.mark.slow
def test_task_lisc_helps_the_calibrated_cohort(task_set):
    # target: ≥ 10 % mean on the calibrated cohort (here one seed)
    _, cs = task_set
    assert _share(cs, "calibrated", 0) >= 0.10


def test_lq_draws_are_the_pilots():
    a = draw_lq_humans(5, np.random.default_rng(4))
    b = draw_lq_cohort(5, np.random.default_rng(4))
    assert [(h.q_scale, h.delay_s, h.noise_sd, h.seed) for h in a] == \
        [(t.q_scale, t.delay_s, t.noise_sd, t.seed) for t in b]


@pytest.mark.parametrize("update", LISC_UPDATES)
@pytest.mark.parametrize("cond", ["NC", "FISC", "LISC"])
def test_design_cohort_is_the_pilots_virtual_subject(paper_design, cond, update):
    """The design's vectorised LQ humans are the pilot's virtual subjects with the LQ traits,
    tick for tick: what the design fits is what the pilot measures (input path included)."""
    cs = dataclasses.replace(paper_design.controllers, lisc_update=update)
    humans = draw_lq_humans(3, np.random.default_rng(11))
    tracks = [make_track(TrackConfig(kind=k, duration=20.0, v=PAPER_PARAMS.v))
              for k in ("step", "v")]
    runs = LQCohort(PAPER_PARAMS, humans, tracks).run(cond, [cs])
    for s, h in enumerate(humans):
        tr = SubjectTraits(q_scale=h.q_scale, delay_s=h.delay_s, noise_sd=h.noise_sd, seed=h.seed)
        for j, track in enumerate(tracks):
            loop = simulate_run(cond, track.config.kind, cs, PAPER_PARAMS, tr, track=track,
                                run_index=1 + j)
            np.testing.assert_allclose(runs.d_m[0, s, j], loop.column("d_m"), atol=1e-12)
            np.testing.assert_allclose(runs.u_a[0, s, j], loop.column("u_a"), atol=1e-12)
