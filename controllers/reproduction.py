"""The reproduction report behind ``lisc paper``: every printed number of the paper beside
ours, with the max abs difference and a status (``reproduced``, ``erratum`` or
``not-reproducible``) and the reason."""
from __future__ import annotations

import dataclasses

import numpy as np

from .cooperation import cooperation_state
from .game import PAPER_HUMAN, vm_game_nash
from .lisc import extended_system, lisc_closed_loop
from .model import PAPER_PARAMS, VMParams, system_matrices
from .nash import coupled_residual
from .nc import design_nc
from .noise_study import NoiseStudyConfig, noise_study
from .published import PUBLISHED
from .riccati import lqr

__all__ = ["ReproRow", "reproduction_rows", "TOLERANCES"]

#: Tolerances (max abs entry) for "reproduced", stated per quantity (SPEC §1, issue 2).
TOLERANCES = {"P_p": 0.005, "Xi_a": 0.003, "Xi_h": 0.003, "K_NC": 0.005}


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


def _row(name, pub, ours, tol, note_ok, note_bad, bad_status="not-reproducible"):
    d = _diff(pub, ours)
    ok = d <= tol
    return ReproRow(name, _l(pub), _l(ours), d, "reproduced" if ok else bad_status,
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
    except Exception:
        stab = False
    rows.append(ReproRow("A", _l(A_printed), _l(sys.A), _diff(A_printed, sys.A), "erratum",
                         "printed A has v at (3,3): d_v is then uncontrollable and unstable "
                         f"(a stabilising LQR exists: {stab}); ḋ_v = v·dθ puts v at (3,4)"))

    care = lqr(sys.A, sys.B, P.Q_p, P.R_p)
    rows.append(_row("P_p", P.P_p, care.P, TOLERANCES["P_p"],
                     "CARE of the printed Q_p, R_p at the paper set",
                     "CARE of the printed Q_p, R_p differs"))
    cs = cooperation_state(sys.A, sys.B, P.P_p, P.Q_p)
    rows.append(_row("Xi_a", P.Xi_a, cs.Xi_a, TOLERANCES["Xi_a"],
                     "rows (d_m, dα) of +[PA+Q−AᵀP]†PB from the printed P_p, Q_p (erratum 3: "
                     "no leading minus)", "cooperation state differs"))
    rows.append(_row("Xi_h", P.Xi_h, cs.Xi_h, TOLERANCES["Xi_h"],
                     "as Xi_a, the u_h columns", "cooperation state differs"))
    rows.append(_row("K_NC", P.K_NC, design_nc(params).K, TOLERANCES["K_NC"],
                     "LQR of the vehicle subsystem, Q = diag(1.21, 8.04), R = 1 (erratum 7)",
                     "NC LQR differs"))

    nash = vm_game_nash(sys, P.Q_a_FI, np.eye(1), np.zeros((2, 2)), PAPER_HUMAN)
    eigs = np.linalg.eigvals(nash.A_cl)
    rows.append(ReproRow(
        "K_nash_from_Q_a_FI", _l(P.K_FI), _l(nash.K[0]), _diff(P.K_FI, nash.K[0]), "erratum",
        "feedback Nash of the printed Q_a_FI, R_a_FI with the human model (residual "
        f"{nash.residual:.1e}, eigs {np.round(np.sort_complex(eigs), 2).tolist()}): the "
        "printed K_FI does not follow from the printed weights (erratum 5)"))

    # Erratum 2: the printed coupled Riccati equation evaluated at the true equilibrium.
    Bs = [sys.B_a, sys.B_h]
    Rs = [[np.eye(1), np.zeros((2, 2))], [np.zeros((1, 1)), PAPER_HUMAN.R_hh]]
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
                         None, "reproduced" if stable else "not-reproducible",
                         "published K_LI and Ξ with the Nash human of the printed Q_a_FI"))

    R_min = float(np.linalg.eigvalsh(P.R_p).min())
    Q_min = float(np.linalg.eigvalsh(P.Q_p).min())
    rows.append(ReproRow("Q_p", _l(P.Q_p), _l(design.npdg.Q_p), _diff(P.Q_p, design.npdg.Q_p),
                         "erratum",
                         f"printed Q_p has λ_min = {Q_min:.3f} < 1, violating the LMI's own "
                         "I ⪯ blkdiag(Q,R): not an output of eq. optim_find_pot_games as printed "
                         "(erratum 6); ours is the LMI on our FISC"))
    rows.append(ReproRow("R_p", _l(P.R_p), _l(design.npdg.R_p), _diff(P.R_p, design.npdg.R_p),
                         "erratum", f"printed R_p has λ_min = {R_min:.3f} < 1 (erratum 6)"))

    cfg = NoiseStudyConfig(seeds=noise_seeds)
    rng = rng if rng is not None else np.random.default_rng(0)
    table = noise_study(sys, [design.fisc.K_a, design.fisc.K_h],
                        [design.fisc.P_a, design.fisc.P_h],
                        [np.array([[design.fisc.R_a[0, 0]]]), design.human.R_hh],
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
