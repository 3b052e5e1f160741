"""lisc.controllers: the plant, the design steps of the paper and the runtime controllers.

Pure numerics (numpy, scipy, cvxpy with Clarabel); nothing here does I/O or knows about a
web server.
"""
from ._validation import DesignError
from .cooperation import XI_METHODS, CooperationState, cooperation_state, reconstruction_error
from .fisc import FISCDesign, design_fisc
from .game import (GlobalCost, HumanModel, PAPER_GLOBAL_COST, PAPER_HUMAN, global_cost,
                   published_fi_nash, vm_game_nash)
from .lisc import (LISCController, LISCDesign, LISCTarget, design_lisc, extended_system, lisc_closed_loop,
                   lisc_mismatch)
from .model import (PAPER_PARAMS, DiscreteSystem, SystemMatrices, VMParams, discretize,
                    system_matrices)
from .nash import NashResult, coupled_residual, feedback_nash
from .nc import design_nc
from .noise_study import NoiseRow, NoiseStudyConfig, noise_study
from .npdg import (NPDGResult, closed_loop_trajectory, csme, differential_distance,
                   epsilon_bound, estimate_gains, identify_npdg, lemma_bound)
from .pipeline import ControllerSet, Design, published_controller_set, run_design
from .published import PUBLISHED
from .riccati import LQRResult, lqr

__all__ = [
    "DesignError", "CooperationState", "cooperation_state", "reconstruction_error", "XI_METHODS", "FISCDesign", "design_fisc",
    "GlobalCost", "HumanModel", "PAPER_GLOBAL_COST", "PAPER_HUMAN", "global_cost",
    "vm_game_nash", "published_fi_nash", "LISCController", "LISCDesign", "LISCTarget", "design_lisc", "extended_system",
    "lisc_closed_loop", "lisc_mismatch", "PAPER_PARAMS", "DiscreteSystem", "SystemMatrices",
    "VMParams", "discretize", "system_matrices", "NashResult", "coupled_residual",
    "feedback_nash", "design_nc", "NoiseRow", "NoiseStudyConfig", "noise_study", "NPDGResult",
    "closed_loop_trajectory", "csme", "differential_distance", "epsilon_bound",
    "estimate_gains", "identify_npdg", "lemma_bound", "ControllerSet", "Design",
    "published_controller_set", "run_design", "PUBLISHED", "LQRResult", "lqr",
]
