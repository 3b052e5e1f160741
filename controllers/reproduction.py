"""The reproduction report behind ``lisc paper``: every printed number of the paper beside
ours, with the max abs difference, a status and the reason. The statuses say what was shown:

* ``reproduced``: computed from the paper's stated inputs alone;
* ``consistent``: agrees with a model whose free parameters were fitted to these very
  numbers (the note says which parameters and how many);
* ``stable``: only a stability claim was checked;
* ``erratum``: the printed number or equation is wrong (the note says why);
* ``not-reproducible``: what the paper leaves out to compute it (the note says what).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg

from ._validation import DesignError
from .cooperation import XI_METHODS, cooperation_state, reconstruction_error
from .game import PAPER_HUMAN, published_fi_nash, split_R_a
from .lisc import LISCTarget, extended_system, lisc_closed_loop, lisc_mismatch
from .model import PAPER_PARAMS, VMParams, system_matrices
from .nash import coupled_residual
from .nc import design_nc
from .noise_study import NoiseStudyConfig, noise_study
from .published import PUBLISHED
from .riccati import lqr

__all__ = ["ReproRow", "reproduction_rows", "TOLERANCES"]

#: Tolerances (max abs entry) for a match, stated per quantity (SPEC §1, issue 2).
TOLERANCES = {"P_p": 0.005, "Xi_a": 0.003, "Xi_h": 0.003, "K_NC": 0.005}

STATUSES = ("reproduced", "consistent", "stable", "erratum", "not-reproducible")

#: What "consistent" means for the model-dependent rows (SPEC §1).
FITTED = ("the paper set's 4 free parameters (v, L, α_e, a_e; the paper prints none but v, "
          "as 1.2) were fitted to the printed P_p and Ξ (P_p's 10 distinct entries and Ξ's 6: 16 numbers): this agreement is what "
          "they were chosen for")


@dataclasses.dataclass(frozen=True)
class ReproRow:
    name: str
    published: object
    ours: object
    max_abs_diff: float | None
    status: str
    note: str

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _l(a):
    a = np.asarray(a)
    if np.iscomplexobj(a):
        return [[float(z.real), float(z.imag)] for z in a.ravel()]
    return np.round(a.astype(float), 6).tolist()


def _diff(a, b) -> float:
    return float(np.abs(np.asarray(a, dtype=float) - np.asarray(b, dtype=float)).max())


def _row(name, pub, ours, tol, note_ok, note_bad, bad_status="not-reproducible",
         ok_status="reproduced"):
    d = _diff(pub, ours)
    ok = d <= tol
    return ReproRow(name, _l(pub), _l(ours), d, ok_status if ok else bad_status,
                    (note_ok if ok else note_bad) + f" (tolerance {tol:g})")


def reproduction_rows(params: VMParams = PAPER_PARAMS, *, design=None, noise_seeds: int = 20,
                      rng: np.random.Generator | None = None) -> list:
    """Build the reproduction rows.

    Parameters
    ----------
    params : the model parameters (the paper set reproduces the printed matrices)
    design : a :class:`controllers.pipeline.Design`, optional; rows comparing the printed
        Q_p, R_p, K_FI with our pipeline use it (computed if None)
    noise_seeds : seeds per SNR for the noise table
    rng : for the noise table (default ``default_rng(0)``)
    """
    from .pipeline import run_design
    sys = system_matrices(params)
    P = PUBLISHED
    rows = []

    # Erratum 1: the printed A (v at row 3, col 3).
    A_printed = sys.A.copy()
    A_printed[2, 3] = 0.0
    A_printed[2, 2] = params.v
    try:
        lqr(A_printed, sys.B, np.eye(4), np.eye(3))
        stab = True
    except DesignError:   # only "no stabilising solution"; any other error is a bug
        stab = False
    rows.append(ReproRow("A", _l(A_printed), _l(sys.A), _diff(A_printed, sys.A), "erratum",
                         "printed A has v at (3,3): d_v is then uncontrollable and unstable "
                         f"(a stabilising LQR exists: {stab}); ḋ_v = v·dθ puts v at (3,4)"))

    care = lqr(sys.A, sys.B, P.Q_p, P.R_p)
    rows.append(_row("P_p", P.P_p, care.P, TOLERANCES["P_p"],
                     f"CARE of the printed Q_p, R_p at the paper set; {FITTED}",
                     "CARE of the printed Q_p, R_p differs", ok_status="consistent"))
    cs = cooperation_state(sys.A, sys.B, P.P_p, P.Q_p)
    rows.append(_row("Xi_a", P.Xi_a, cs.Xi_a, TOLERANCES["Xi_a"],
                     "rows (d_m, dα) of +[PA+Q−AᵀP]†PB from the printed P_p, Q_p (erratum 3: "
                     f"no leading minus); {FITTED}", "cooperation state differs",
                     ok_status="consistent"))
    rows.append(_row("Xi_h", P.Xi_h, cs.Xi_h, TOLERANCES["Xi_h"],
                     f"as Xi_a, the u_h columns; {FITTED}", "cooperation state differs",
                     ok_status="consistent"))
    rows.append(_row("K_NC", P.K_NC, design_nc(params).K, TOLERANCES["K_NC"],
                     "LQR of the vehicle subsystem with Q = diag(1.21, 8.04), R = 1 (erratum "
                     "7); the 2 weights were back-solved from the 2 printed gains (1.21 = 1.1², "
                     "8.04 = 3.2² − 2·1.1), so this shows only that the gain is an LQR",
                     "NC LQR differs", ok_status="consistent"))

    # The cooperation state as an estimate (erratum 10): the printed Ξ along the Nash loop
    # of the printed Q_a_FI, beside the correct-costate and least-squares forms.
    nash = published_fi_nash(sys)
    K0 = np.vstack(nash.K)
    errs = {m: reconstruction_error(sys.A, sys.B, K0, np.hstack([c.Xi_a, c.Xi_h]))
            for m in XI_METHODS
            for c in [cooperation_state(sys.A, sys.B, P.P_p, P.Q_p, method=m, K=K0)]}
    errs["printed"] = reconstruction_error(sys.A, sys.B, K0, np.hstack([P.Xi_a, P.Xi_h]))
    rows.append(ReproRow(
        "Xi_reconstruction", "x_κ estimates [d_m, dα] (implied)",
        {k: round(v, 4) for k, v in errs.items()}, None, "erratum",
        "relative RMS error of [d_m, dα] from Ξ·u along the Nash loop of the printed Q_a_FI, "
        f"x0 ~ N(0, I) (Ξ = 0 gives 1): the printed Ξ {errs['printed']:.3f} is worse than no "
        f"estimate; the correct costate (λ̇ = −Qx − Aᵀλ) gives {errs['costate']:.3f}, the "
        f"least-squares Ξ {errs['least-squares']:.3f} (erratum 10)"))

    eigs = np.linalg.eigvals(nash.A_cl)
    rows.append(ReproRow(
        "K_nash_from_Q_a_FI", _l(P.K_FI), _l(nash.K[0]), _diff(P.K_FI, nash.K[0]), "erratum",
        "feedback Nash of the printed Q_a_FI, R_a_FI with the human model (residual "
        f"{nash.residual:.1e}, eigs {np.round(np.sort_complex(eigs), 2).tolist()}): the "
        "printed K_FI does not follow from the printed weights (erratum 5)"))

    # Erratum 2: the printed coupled Riccati equation evaluated at the true equilibrium.
    Bs = [sys.B_a, sys.B_h]
    Rs = [[*split_R_a(PUBLISHED.R_a_FI)], [np.zeros((1, 1)), PAPER_HUMAN.R_hh]]
    Qs = [P.Q_a_FI, PAPER_HUMAN.Q]
    # As printed, only the j = i term of the sum is dimensionally valid for every player;
    # it enters with a minus sign where the correct condition has K_iᵀR_iiK_i with a plus.
    printed_res = 0.0
    for i in range(2):
        G = nash.P[i] @ Bs[i] @ np.linalg.solve(Rs[i][i], Bs[i].T) @ nash.P[i]
        res = nash.A_cl.T @ nash.P[i] + nash.P[i] @ nash.A_cl + Qs[i] - G
        printed_res = max(printed_res, float(np.abs(res).max()))
    rows.append(ReproRow("coupled_riccati", "eq. sol_i_Ric as printed", printed_res,
                         None, "erratum",
                         f"the printed equation leaves a residual of {printed_res:.3g} at the "
                         "feedback Nash solution; the corrected form (Engwerda ch. 8) leaves "
                         f"{coupled_residual(sys.A, Bs, Qs, Rs, nash.P):.1e} (erratum 2)"))

    design = design if design is not None else run_design(params)
    rows.append(ReproRow(
        "K_FI", _l(P.K_FI), _l(design.fisc.K_a), _diff(P.K_FI, design.fisc.K_a),
        "not-reproducible",
        f"our bilevel SQP (θ0 as printed, J_g = ½tr P_g over x0 ~ N(0,I), erratum 9) reaches "
        f"J_g = {design.fisc.J_g:.4f}; the printed Q_a_FI gives "
        f"{_jg(sys, nash):.4f}; the paper's x0/τ are not given"))

    Ae, Be = extended_system(sys, P.Xi_a)
    ctrb = np.hstack([np.linalg.matrix_power(Ae, k) @ Be for k in range(5)])
    rank = int(np.linalg.matrix_rank(ctrb))
    rows.append(ReproRow("extended_system", "stabilisable (implied)", f"controllability rank {rank}/5",
                         None, "erratum",
                         "x_κ − Ξ_a u_a is constant under u̇_a: two uncontrollable modes at 0; "
                         "LISC is designed on the controllable part (erratum 4)"))

    A_li = lisc_closed_loop(sys, P.K_LI, nash.K[1], P.Xi_a, P.Xi_h)
    e_li = np.linalg.eigvals(A_li)
    stable = bool(e_li.real.max() < 0)
    rows.append(ReproRow("LISC_closed_loop", "stable", {"stable": stable, "eigs": _l(np.sort_complex(e_li))},
                         None, "stable" if stable else "not-reproducible",
                         "only stability is checked: published K_LI and Ξ with the Nash human of "
                         "the printed Q_a_FI"))
    printed = LISCTarget(K_FI=np.reshape(P.K_FI, (1, 4)), K_h=nash.K[1], Xi_a=P.Xi_a,
                         Xi_h=P.Xi_h)
    mis, _ = lisc_mismatch(sys, P.K_LI, printed)
    rows.append(ReproRow(
        "LISC_vs_printed_K_FI", "LISC approximates FISC (implied)",
        {"relative_L2_mismatch_u_a": round(mis, 4)}, None, "not-reproducible",
        f"the published K_LI misses the u_a of the printed K_FI by {mis:.0%} (relative L2 over "
        "t ≥ 0, x0 ~ N(0, I), u_a(0) = 0, the Nash human of the printed Q_a_FI): the nested "
        "optimisation's settings (x0, horizon, bounds) are not given"))
    ours_li = {"mismatch": _l(design.lisc.K_LI)}
    note_li = (f"ours by the {design.lisc_objective} objective: {design.lisc_note}. The "
               "mismatch design (eq. optim_varga_k on our FISC, rho = "
               f"{design.lisc.rho:g}) is the paper's objective; the paper gives neither its "
               "x0, horizon nor regulariser, and its K_LI was fitted to its own K_FI. "
               "`lisc design` defaults to the task objective (d_m RMSE on the study's "
               "courses over a design cohort of LQ humans; docs/lisc-xi.md)")
    if design.lisc_task is not None:
        ours_li["task"] = _l(design.lisc_task.K_LI)
    rows.append(ReproRow("K_LI", _l(P.K_LI), ours_li, _diff(P.K_LI, design.lisc.K_LI),
                         "not-reproducible", note_li))

    # Q_p, R_p: (b) and (c) of the LMI are homogeneous in (P_p, Q_p, R_p), so a scaled
    # solution solves them too; only (d)'s I ⪯ blkdiag(Q, R) fixes the scale.
    M = scipy.linalg.block_diag(P.Q_p, P.R_p)
    lam = float(np.linalg.eigvalsh(M).min())
    lam_scaled = float(np.linalg.eigvalsh(M / lam).min())
    K_pot = np.linalg.solve(P.R_p, sys.B.T @ P.P_p)      # (c) defines K̂ from P_p, R_p
    A_pot = sys.A - sys.B @ K_pot
    res_b = A_pot.T @ P.P_p + P.P_p @ A_pot + P.Q_p + K_pot.T @ P.R_p @ K_pot
    rel_b = float(np.abs(res_b).max() / np.abs(P.Q_p).max())
    norm_ok = abs(lam_scaled - 1) < 1e-9 and rel_b < 0.01
    note = (f"a normalised LMI output: (b) and (c) are homogeneous, and (b) holds for the "
            f"printed triple to {rel_b:.1%} of max|Q_p| (with K̂ = R_p⁻¹BᵀP_p from (c)); the "
            f"printed λ_min(blkdiag(Q_p, R_p)) = {lam:.3f} violates (d)'s I ⪯ blkdiag, and "
            f"divided by it the triple meets (d) with λ_min = {lam_scaled:.3f}. The scale the "
            "paper printed is its own choice (erratum 6); ours is the LMI on our FISC")
    for name, pub, ours in (("Q_p", P.Q_p, design.npdg.Q_p), ("R_p", P.R_p, design.npdg.R_p)):
        rows.append(ReproRow(name, _l(pub), _l(ours), _diff(pub, ours),
                             "consistent" if norm_ok else "erratum", note))
    rows.append(ReproRow(
        "K_a_from_printed_NPDG", _l(P.K_FI), _l(K_pot[0]), _diff(P.K_FI, K_pot[0]), "erratum",
        f"the automation gain implied by the printed P_p, R_p (R_p⁻¹BᵀP_p, first row) is "
        f"{_diff(K_pot[0], nash.K[0]):.3f} from the Nash gain of the printed Q_a_FI and "
        f"{_diff(K_pot[0], P.K_FI):.3f} from the printed K_FI: evidence that the printed K_FI "
        "is the misprint (erratum 5)"))

    cfg = NoiseStudyConfig(seeds=noise_seeds)
    rng = rng if rng is not None else np.random.default_rng(0)
    table = noise_study(sys, [design.fisc.K_a, design.fisc.K_h],
                        [design.fisc.P_a, design.fisc.P_h],
                        [design.fisc.R_aa, design.human.R_hh],
                        config=cfg, rng=rng)
    pub = [list(r) for r in P.noise_table]
    ours = [[r.snr_db, round(r.max_sigma_mean, 4), round(r.max_dx_mean, 4),
             round(r.delta_mean, 3)] for r in table]
    rows.append(ReproRow("noise_table", pub, ours, _diff([r[1:] for r in pub],
                                                         [r[1:] for r in ours]),
                         "not-reproducible",
                         f"means over {noise_seeds} seeds; the paper gives neither x0, horizon "
                         "nor its SNR definition. Ours: one 10 s run per state from 0.1, 25 Hz, "
                         "SNR per channel on x and u; the trend (all columns fall with SNR) is "
                         "the comparable part"))

    p = P.p_H2
    equiv = max(p) < 0.05
    rows.append(ReproRow("TOST_H2_rule", "equivalent (H2 accepted)", f"equivalent: {equiv}",
                         None, "erratum",
                         f"p = {list(p)} at α = 0.05: equivalence needs both one-sided p < α "
                         "(erratum 8); the paper's bounds are not stated"))
    return rows


def _jg(sys, nash):
    from .game import global_cost
    return global_cost(nash.A_cl, np.vstack(nash.K))
