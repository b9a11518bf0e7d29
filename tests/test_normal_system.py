"""The factorised normal matrix shared by the graph's covariance computations (backend/normal.py)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from posegraph_map.backend.normal import NormalSystem


def _A(seed: int, m: int = 200, n: int = 30) -> sp.csr_matrix:
    rs = np.random.RandomState(seed)
    return (sp.random(m, n, density=0.1, random_state=rs, format="csr") + sp.eye(m, n, format="csr")).tocsr()


def test_solve_and_quadratic_forms_match_the_dense_inverse():
    A = _A(1)
    N = (A.T @ A).toarray() + 1e-12 * np.eye(A.shape[1])
    Y = np.random.default_rng(2).normal(size=(A.shape[1], 7))
    system = NormalSystem(A)
    np.testing.assert_allclose(system.solve(Y), np.linalg.solve(N, Y), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(system.solve(Y[:, 0]), np.linalg.solve(N, Y[:, 0]), rtol=1e-10, atol=1e-12)
    expected = np.einsum("ij,ij->j", Y, np.linalg.solve(N, Y))
    np.testing.assert_allclose(system.quadratic_forms(Y), expected, rtol=1e-10)
    np.testing.assert_allclose(system.quadratic_forms(Y[:, 2]), expected[2:3], rtol=1e-10)


def test_quadratic_forms_fall_back_to_solves_when_the_factor_has_no_positive_diagonal(monkeypatch):
    A = _A(3)
    Y = np.random.default_rng(4).normal(size=(A.shape[1], 5))
    system = NormalSystem(A)
    fast = system.quadratic_forms(Y)
    fallback = NormalSystem(A)
    monkeypatch.setattr(fallback, "_triangular", lambda: None)  # as for a numerically singular N
    np.testing.assert_allclose(fallback.quadratic_forms(Y), fast, rtol=1e-10)


def test_an_empty_system_answers_zeros():
    system = NormalSystem(sp.csr_matrix((4, 0)))
    assert system.solve(np.zeros((0, 3))).shape == (0, 3)
    assert np.array_equal(system.quadratic_forms(np.zeros((0, 3))), np.zeros(3))
