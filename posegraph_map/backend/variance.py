"""Variance component estimation: each factor group's noise re-estimated from its own residuals.

Förstner (1979) / Helmert: with the whitened, linearised system ``A x = b`` at the solution,
``N = A^T A``, the redundancy of a group g of rows is

    r_g = dof_g - tr(A_g N^-1 A_g^T)             (sum of the rows' redundancy numbers)

and its squared whitened residual ``Omega_g = |b_g|^2``. If the group's sigmas are right,
``E[Omega_g] = r_g``; the variance component ``Omega_g / r_g`` rescales the group's variances,
and the solve is repeated until every component is ~1. Summed over all groups the
redundancies give the familiar ``m - n``.

The trace is exact (every row's redundancy number) for small graphs and a Hutchinson estimate
(Rademacher probes, seeded) for large ones; a group's rows may be any subset of its factors'
whitened rows (e.g. the rotation and the translation rows of the arm priors).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

EXACT_ROWS = 4000  # rows of the whitened system up to which every redundancy number is computed
PROBES = 48  # Hutchinson probes per group beyond it
DENSE_VARIABLES = 3000  # variables up to which N is inverted densely for the exact redundancy numbers


@dataclass
class Component:
    """Rows of the whitened system that share one variance factor."""

    rows: np.ndarray  # row indices into the stacked system
    dof: float  # the rows' degrees of freedom (fewer than rows where a factor is rank deficient)


@dataclass
class ComponentEstimate:
    omega: float  # squared whitened residual
    redundancy: float
    factor: float | None  # omega / redundancy, None without redundancy


def factor_row_offsets(graph: gtsam.NonlinearFactorGraph) -> np.ndarray:
    """First row of each factor in the stacked whitened system (graph order)."""
    dims = [graph.at(i).dim() if graph.at(i) is not None else 0 for i in range(graph.size())]
    return np.concatenate([[0], np.cumsum(dims)]).astype(int)


def whitened_system(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> tuple[sp.csr_matrix, np.ndarray]:
    """(A, b) of the linearised graph: whitened Jacobian (robust weights included) and right-hand side."""
    linear = graph.linearize(values)
    ijv = linear.sparseJacobian_()
    rows, cols, vals = ijv[0].astype(int) - 1, ijv[1].astype(int) - 1, ijv[2]
    n_rows, n_cols = int(factor_row_offsets(graph)[-1]), int(values.dim()) + 1
    full = sp.csr_matrix((vals, (rows, cols)), shape=(n_rows, n_cols))
    return full[:, : n_cols - 1].tocsr(), np.asarray(full[:, n_cols - 1].todense()).ravel()


def estimate(A: sp.csr_matrix, b: np.ndarray, components: dict[str, Component], seed: int = 0) -> dict[str, ComponentEstimate]:
    """Omega, redundancy and variance factor of every component at the solution of ``A x = b``."""
    n = A.shape[1]
    N = (A.T @ A).tocsc() + 1e-12 * sp.identity(n, format="csc")
    out = {}
    if A.shape[0] <= EXACT_ROWS and n <= DENSE_VARIABLES:
        # diagonal of A N^-1 A^T (1 - redundancy numbers) through the dense inverse of the small N:
        # one n x n inversion instead of a sparse solve with every row as a right-hand side
        N_inv = np.linalg.inv(N.toarray())
        hat = np.asarray((A @ N_inv) * A.toarray()).sum(axis=1) if n else np.zeros(A.shape[0])
        for name, c in components.items():
            out[name] = _component(b, c, float(np.sum(hat[c.rows])))
        return out
    # N is symmetric positive definite: a symmetric ordering without pivoting keeps the fill small
    lu = spla.splu(N, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    if A.shape[0] <= EXACT_ROWS:
        At = A.T.toarray()
        hat = np.einsum("ij,ji->i", A.toarray(), lu.solve(At))
        for name, c in components.items():
            out[name] = _component(b, c, float(np.sum(hat[c.rows])))
        return out
    rng = np.random.default_rng(seed)
    for name, c in components.items():
        Z = rng.choice([-1.0, 1.0], size=(len(c.rows), PROBES))
        Y = np.asarray(A[c.rows].T @ Z)
        trace = float(np.mean(np.sum(Y * lu.solve(Y), axis=0)))
        out[name] = _component(b, c, trace)
    return out


def _component(b: np.ndarray, c: Component, trace: float) -> ComponentEstimate:
    omega = float(np.sum(b[c.rows] ** 2))
    r = float(c.dof - trace)
    return ComponentEstimate(omega, r, omega / r if r > 0 else None)
