import numpy as np
import pytest

from controllers import DesignError, lqr
from controllers.nc import design_nc, vehicle_subsystem
from controllers import VMParams


@pytest.mark.parametrize("q,r", [(1.0, 1.0), (4.0, 0.5), (1e-3, 10.0)])
def test_scalar_integrator_closed_form(q, r):
    res = lqr([[0.0]], [[1.0]], [[q]], [[r]])
    assert res.P[0, 0] == pytest.approx(np.sqrt(q * r), rel=1e-12)
    assert res.K[0, 0] == pytest.approx(np.sqrt(q / r), rel=1e-12)
    assert res.residual < 1e-12


def test_residual_is_small_and_P_symmetric(rng):
    A = rng.standard_normal((4, 4))
    B = rng.standard_normal((4, 2))
    res = lqr(A, B, np.eye(4), np.eye(2))
    assert res.residual < 1e-10
    np.testing.assert_array_equal(res.P, res.P.T)
    assert res.closed_loop_eigs.real.max() < 0


def test_not_stabilisable_raises():
    # An unstable mode the input does not reach.
    with pytest.raises(DesignError):
        lqr([[1.0, 0.0], [0.0, -1.0]], [[0.0], [1.0]], np.eye(2), [[1.0]])


@pytest.mark.parametrize("kwargs,match", [
    (dict(A=[[0.0, 1.0]], B=[[1.0]], Q=[[1.0]], R=[[1.0]]), "A: expected a square"),
    (dict(A=[[0.0]], B=[[1.0], [1.0]], Q=[[1.0]], R=[[1.0]]), "B: expected 1 rows"),
    (dict(A=[[0.0]], B=[[1.0]], Q=[[1.0]], R=[[0.0]]), "R: expected a positive definite"),
    (dict(A=[[np.nan]], B=[[1.0]], Q=[[1.0]], R=[[1.0]]), "A: contains non-finite"),
    (dict(A=np.zeros((2, 2)), B=np.ones((2, 1)), Q=[[1.0, 2.0], [0.0, 1.0]], R=[[1.0]]),
     "Q: expected a symmetric"),
])
def test_bad_arguments_name_the_matrix(kwargs, match):
    with pytest.raises(ValueError, match=match):
        lqr(**kwargs)


@pytest.mark.parametrize("v", [1.2, 1.25, 3.0])
def test_nc_gain_is_printed_value_for_any_v(v):
    # Paper: K_NC = [1.1, 3.2]; tolerance 0.005 (issue 2). Independent of v (erratum 7).
    K = design_nc(VMParams(v=v)).K
    np.testing.assert_allclose(K, [[1.1, 3.2]], atol=0.005)


def test_vehicle_subsystem_shape():
    A, B = vehicle_subsystem()
    assert A.shape == (2, 2) and B.shape == (2, 1)
