import numpy as np
import pytest
from scipy import sparse

from anatomap.planner.mapping.acquisition import (
    ExpectedImprovement,
    expected_improvement,
    vertex_values,
)


def test_ei_closed_form_botorch_value():
    # BoTorch's reference: mean -0.5, variance 1, best_f 0 -> 0.19780
    ei = expected_improvement(np.array([-0.5]), np.array([1.0]), best_f=0.0, xi=0.0)
    assert ei[0] == pytest.approx(0.19780, abs=1e-5)


def test_ei_with_xi_matches_shifted_incumbent():
    a = expected_improvement(np.array([0.3]), np.array([0.2]), best_f=0.5, xi=0.01)
    b = expected_improvement(np.array([0.3]), np.array([0.2]), best_f=0.51, xi=0.0)
    assert a[0] == pytest.approx(b[0])


def test_ei_zero_std_is_plain_improvement():
    ei = expected_improvement(np.array([0.9, 0.1]), np.array([0.0, 0.0]), best_f=0.5, xi=0.01)
    assert ei == pytest.approx([0.39, 0.0])


def test_ei_nonnegative_and_monotone_in_std():
    mean = np.full(5, 0.2)
    std = np.linspace(0.01, 0.5, 5)
    ei = ExpectedImprovement(best_f=0.6, xi=0.01)(mean, std)
    assert np.all(ei >= 0)
    assert np.all(np.diff(ei) > 0)


def test_vertex_values_max_per_row_and_empty_rows():
    inc = sparse.csr_matrix(np.array([[1, 0, 1, 0], [0, 0, 0, 0], [0, 1, 1, 1]], dtype=bool))
    ei = np.array([0.1, 0.7, 0.3, 0.2])
    assert vertex_values(inc, ei) == pytest.approx([0.3, 0.0, 0.7])
