"""Variance component estimation: each factor group's noise re-estimated from its own residuals.

Förstner (1979) / Helmert: with the whitened, linearised system ``A x = b`` at the solution,
``N = A^T A``, the redundancy of a group g of rows is

    r_g = dof_g - tr(A_g N^-1 A_g^T)             (sum of the rows' redundancy numbers)

and its squared whitened residual ``Omega_g = |b_g|^2``. If the group's sigmas are right,
``E[Omega_g] = r_g``; the variance component ``Omega_g / r_g`` rescales the group's variances,
and the solve is repeated until every component is ~1. Summed over all groups the
redundancies give the familiar ``m - n``.

The trace is exact (a dense inverse of ``N``) for small graphs and a Hutchinson estimate
(Rademacher probes, seeded) for large ones; a group's rows may be any subset of its factors'
whitened rows (e.g. the rotation and the translation rows of the arm priors).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

DENSE_LIMIT = 2500  # variables' total dimension up to which N^-1 is formed densely
PROBES = 48  # Hutchinson probes per group beyond it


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
    N = (A.T @ A).tocsc()
    n = N.shape[0]
    out = {}
    if n <= DENSE_LIMIT:
        N_inv = np.linalg.inv(N.toarray() + 1e-12 * np.eye(n))
        for name, c in components.items():
            Ag = A[c.rows].toarray()
            trace = float(np.sum((Ag @ N_inv) * Ag))
            out[name] = _component(b, c, trace)
        return out
    lu = spla.splu(N + 1e-12 * sp.identity(n, format="csc"))
    rng = np.random.default_rng(seed)
    for name, c in components.items():
        Ag = A[c.rows]
        Z = rng.choice([-1.0, 1.0], size=(len(c.rows), PROBES))
        Y = np.asarray(Ag.T @ Z)
        X = lu.solve(Y)
        trace = float(np.mean(np.sum(Y * X, axis=0)))
        out[name] = _component(b, c, trace)
    return out


def _component(b: np.ndarray, c: Component, trace: float) -> ComponentEstimate:
    omega = float(np.sum(b[c.rows] ** 2))
    r = float(c.dof - trace)
    return ComponentEstimate(omega, r, omega / r if r > 0 else None)
