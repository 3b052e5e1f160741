"""One closed-loop tick of a run, and the run's sample record (SPEC §3–4)."""
from __future__ import annotations

import math

import numpy as np

from .human_input import InputMap
from .plant import Plant
from .references import Track
from .runtime import measure

__all__ = ["ClosedLoop", "COLUMNS", "rmse", "ReplayMismatch"]

#: The sample record, one row per tick k (state and inputs at the start of tick k).
COLUMNS = ("k", "t", "s", "d_m", "d_alpha", "d_v", "d_theta", "r_m", "kappa", "u_a",
           "uh_a", "uh_alpha", "axis_0", "axis_1", "stale", "paused", "lateness", "view")
_C = {name: i for i, name in enumerate(COLUMNS)}


def rmse(d_m) -> float:
    """``sqrt(mean(d_m²))`` over the run's samples (paper: Evaluation Criteria)."""
    d = np.asarray(d_m, dtype=float)
    if d.size == 0:
        raise ValueError("rmse: no samples")
    return float(np.sqrt(np.mean(d * d)))


class ReplayMismatch(ValueError):
    """Recorded samples that :meth:`ClosedLoop.replay` does not reproduce."""


#: What a replay must reproduce of each recorded row: the plant's state and both
#: controllers' inputs (the automation's u_a carries LISC's integrator).
_CHECKED = tuple(_C[c] for c in ("d_m", "d_alpha", "d_v", "d_theta", "u_a", "uh_a",
                                 "uh_alpha"))


class ClosedLoop:
    """A run: plant, references, one condition's controller and the human's axes.

    :meth:`tick` is the whole of one 25 Hz step and is deterministic in its arguments, so a
    run driven by a real-time scheduler and a headless replay of the same inputs record the
    same samples.
    """

    def __init__(self, track: Track, controller, plant: Plant, input_map: InputMap = InputMap(),
                 x0=None):
        if abs(plant.dt - track.config.dt) > 1e-12:
            raise ValueError(f"plant dt {plant.dt} differs from the track's {track.config.dt}")
        self.track = track
        self.controller = controller
        self.plant = plant
        self.input_map = input_map
        self.x = np.zeros(4) if x0 is None else np.array(x0, dtype=float)
        self.u_a = 0.0
        self.k = 0
        self.samples = np.zeros((track.n_ticks, len(COLUMNS)))
        self._needs = controller.needs
        self._n_ticks = track.n_ticks   # read by every tick (a property of the track)

    @property
    def done(self) -> bool:
        return self.k >= self._n_ticks

    @property
    def dt(self) -> float:
        return self.plant.dt

    def tick(self, axes=(0.0, 0.0), *, stale: bool = False, paused: bool = False,
             lateness: float = 0.0, view: int = 0) -> np.ndarray:
        """Advance one tick with the human's held axes; returns the recorded row.

        Parameters
        ----------
        axes : (2,) the human's axes in [−1, 1] for this tick (zero if the input is stale)
        stale : the input was older than the limit (recorded as a flag)
        paused : the first tick after a pause (recorded as a flag)
        lateness : the scheduler's lateness of this tick in s (recorded)
        view : what the subject's display showed (recorded): 0 top-down, 1 chase
        """
        if self.done:
            raise RuntimeError("the run is over")
        k, x, tr = self.k, self.x, self.track
        a0, a1 = (0.0, 0.0) if stale else (float(axes[0]), float(axes[1]))
        if not (math.isfinite(a0) and math.isfinite(a1)):
            raise ValueError("axes: expected finite numbers")
        u_h = self.input_map.to_rates((a0, a1))
        xs = x.tolist()     # Python floats once, for the controller, the row and the plant
        u_a = float(self.controller.step(measure(self._needs, xs), u_h, self.plant.dt))
        self.u_a = u_a
        row = self.samples[k]
        kappa, r_m = tr.kappa.item(k), tr.r_m.item(k)
        row[:] = (k, tr.t.item(k), tr.s.item(k), *xs, r_m, kappa, u_a, u_h[0], u_h[1], a0, a1,
                  float(stale), float(paused), lateness, float(view))
        self.x = self.plant.step(xs, u_a, u_h, kappa=kappa, dr_m=tr.r_m.item(k + 1) - r_m)
        self.k = k + 1
        return row

    def replay(self, rows, *, atol: float = 1e-9) -> int:
        """Drive a fresh loop again through recorded rows ``rows`` ((m, len(COLUMNS)), in k
        order from k = 0): each row's axes and flags go into :meth:`tick`, and the state and
        inputs it recorded must come out again within ``atol``. Afterwards the loop (plant
        state, the controller's own state, k) is where the recording left it, so a run cut
        off on one server continues on another. Returns m; raises :class:`ReplayMismatch`
        at the first row that differs or is out of order."""
        rows = np.asarray(rows, dtype=float).reshape(-1, len(COLUMNS))
        if self.k != 0:
            raise RuntimeError("replay: the loop has ticked already")
        if len(rows) > self.track.n_ticks:
            raise ReplayMismatch(f"replay: {len(rows)} rows for a run of {self.track.n_ticks}")
        ia0, ia1, ist, ipa, ila, ivi = (_C[c] for c in ("axis_0", "axis_1", "stale", "paused",
                                                       "lateness", "view"))
        for i, rec in enumerate(rows):
            if int(rec[_C["k"]]) != i:
                raise ReplayMismatch(f"replay: row {i} records k = {int(rec[_C['k']])}")
            got = self.tick((rec[ia0], rec[ia1]), stale=bool(rec[ist]), paused=bool(rec[ipa]),
                            lateness=float(rec[ila]), view=int(rec[ivi]))
            diff = max(abs(got[j] - rec[j]) for j in _CHECKED)
            if not diff <= atol:
                raise ReplayMismatch(f"replay: k = {i} differs from its record by {diff:.3g}")
        return len(rows)

    def column(self, name: str) -> np.ndarray:
        """One column of the samples recorded so far."""
        return self.samples[: self.k, _C[name]]

    def rmse(self) -> float:
        return rmse(self.column("d_m"))
