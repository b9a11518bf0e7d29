"""Variance component estimation: redundancy numbers and variance factors (backend/variance.py)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from posegraph_map.backend import variance as vce


def _system(rng, m=300, n=40):
    A = sp.random(m, n, density=0.15, random_state=np.random.RandomState(3), format="csr") + sp.eye(m, n, format="csr")
    return A.tocsr(), rng.normal(size=m)


def test_redundancies_sum_to_rows_minus_unknowns_and_the_forward_and_lu_solve_paths_agree(monkeypatch):
    rng = np.random.default_rng(5)
    A, b = _system(rng)
    x = np.linalg.lstsq(A.toarray(), b, rcond=None)[0]
    r = b - A @ x  # residual at the solution, as the graph gives it
    comps = {"g1": vce.Component(np.arange(0, 120), 120.0), "g2": vce.Component(np.arange(120, 300), 180.0)}
    forward = vce.estimate(A, r, comps)
    assert abs(forward["g1"].redundancy + forward["g2"].redundancy - (300 - 40)) < 1e-8
    # exact redundancy numbers from the hat matrix
    H = A.toarray() @ np.linalg.solve((A.T @ A).toarray(), A.toarray().T)
    assert abs(forward["g1"].redundancy - (120 - np.trace(H[:120, :120]))) < 1e-8
    assert abs(forward["g1"].omega - float(r[:120] @ r[:120])) < 1e-12
    monkeypatch.setattr(vce, "LU_SOLVE_REDUNDANCY", True)  # SuperLU's solve, column by column
    lu = vce.estimate(A, r, comps)
    for name in comps:
        assert abs(lu[name].redundancy - forward[name].redundancy) < 1e-8


def test_the_hutchinson_estimate_is_the_same_with_one_forward_substitution_as_with_lu_solves(monkeypatch):
    """Beyond EXACT_ROWS the probes (seeded, drawn group by group) give the same trace by either path."""
    rng = np.random.default_rng(6)
    A, b = _system(rng)
    comps = {"g1": vce.Component(np.arange(0, 120), 120.0), "g2": vce.Component(np.arange(120, 300), 180.0)}
    monkeypatch.setattr(vce, "EXACT_ROWS", 10)
    forward = vce.estimate(A, b, comps)
    monkeypatch.setattr(vce, "LU_SOLVE_REDUNDANCY", True)
    lu = vce.estimate(A, b, comps)
    H = A.toarray() @ np.linalg.solve((A.T @ A).toarray(), A.toarray().T)
    for name, c in comps.items():
        assert abs(lu[name].redundancy - forward[name].redundancy) < 1e-9 * c.dof
        exact = c.dof - np.trace(H[np.ix_(c.rows, c.rows)])
        assert forward[name].redundancy != exact  # an estimate (48 probes), not the exact trace ...
        assert abs(forward[name].redundancy - exact) < 0.15 * c.dof  # ... but near it


def test_variance_factor_finds_a_group_whose_sigma_is_wrong():
    """Two groups measure the same unknowns; one is told sigma 1 but has sigma 3: its factor is ~9."""
    rng = np.random.default_rng(8)
    n = 10
    x_true = rng.normal(size=n)
    G1, G2 = rng.normal(size=(400, n)), rng.normal(size=(400, n))
    y1 = G1 @ x_true + rng.normal(0, 1.0, 400)
    y2 = G2 @ x_true + rng.normal(0, 3.0, 400)
    A = sp.csr_matrix(np.vstack([G1, G2]))
    y = np.concatenate([y1, y2])
    x = np.linalg.lstsq(A.toarray(), y, rcond=None)[0]
    est = vce.estimate(A, y - A @ x, {"ok": vce.Component(np.arange(400), 400.0), "bad": vce.Component(np.arange(400, 800), 400.0)})
    assert 0.8 < est["ok"].factor < 1.8  # pulled a little by the bad group's misfit
    assert 6.0 < est["bad"].factor < 12.0
