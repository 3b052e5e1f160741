import numpy as np
import pytest
import scipy.linalg

from controllers import VMParams, discretize, system_matrices


def test_paper_set_matrices():
    m = system_matrices()
    v, L = 1.25, 2.60
    assert m.A[2, 3] == v and m.A[2, 2] == 0  # erratum 1: ḋ_v = v·dθ
    assert m.A[1, 1] == -1
    np.testing.assert_allclose(m.B_a.ravel(), [L * v, 0, 0, v])
    np.testing.assert_allclose(m.B_h[:, 0], [np.sin(1.0961), 0, 0, 0])
    np.testing.assert_allclose(m.B_h[:, 1], [2.88 * np.cos(1.0961), 1, 0, 0])


def test_velocity_is_configurable():
    m = system_matrices(VMParams(v=1.2))
    assert m.A[2, 3] == 1.2 and m.B_a[3, 0] == 1.2


def test_zoh_equals_matrix_exponential():
    m = system_matrices()
    d = discretize(m.A, m.B, 0.04)
    np.testing.assert_allclose(d.Ad, scipy.linalg.expm(m.A * 0.04), rtol=1e-13, atol=1e-15)
    # Bd = ∫_0^dt e^{Aτ} dτ B, by quadrature of the exponential.
    taus = np.linspace(0, 0.04, 2001)
    integral = np.trapezoid([scipy.linalg.expm(m.A * t) for t in taus], taus, axis=0)
    np.testing.assert_allclose(d.Bd, integral @ m.B, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("field,value", [("v", 0.0), ("v", -1.0), ("L", 0.0), ("a_e", -2.0),
                                         ("v", float("nan")), ("alpha_e", float("inf"))])
def test_bad_params_raise(field, value):
    with pytest.raises(ValueError, match=field):
        VMParams(**{field: value})


def test_params_from_dict_rejects_unknown_and_non_numbers():
    with pytest.raises(ValueError, match="unknown"):
        VMParams.from_dict({"v": 1.0, "speed": 2})
    with pytest.raises(ValueError, match="params.v"):
        VMParams.from_dict({"v": "fast"})
    assert VMParams.from_dict({"v": 1.2}).v == 1.2


def test_discretize_rejects_bad_dt():
    with pytest.raises(ValueError, match="dt"):
        discretize([[0.0]], [[1.0]], 0.0)
