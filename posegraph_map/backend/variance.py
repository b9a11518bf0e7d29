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

from posegraph_map.backend.normal import NormalSystem

EXACT_ROWS = 4000  # rows of the whitened system up to which every redundancy number is computed
PROBES = 48  # Hutchinson probes per group beyond it
LU_SOLVE_REDUNDANCY = False  # True: N^-1 applied by SuperLU's solve, column by column (the same numbers, slower)
BLOCK_ROWS = 512  # rows whose exact redundancy numbers are computed together (bounds the dense n x rows block)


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


def estimate(A: sp.csr_matrix, b: np.ndarray, components: dict[str, Component], seed: int = 0,
             normal: NormalSystem | None = None) -> dict[str, ComponentEstimate]:
    """Omega, redundancy and variance factor of every component at the solution of ``A x = b``.

    ``normal``: ``A``'s normal system already factorised (``normal.NormalSystem``), else it is here.
    The redundancy numbers' ``a_r^T N^-1 a_r`` are quadratic forms: one forward substitution with
    the factor for all rows (or all probes) at once (``NormalSystem.quadratic_forms``).
    """
    A = sp.csr_matrix(A)
    normal = NormalSystem(A) if normal is None else normal
    quad = _lu_solve_quadratic_forms(normal) if LU_SOLVE_REDUNDANCY else normal.quadratic_forms
    out = {}
    if A.shape[0] <= EXACT_ROWS:
        hat = np.zeros(A.shape[0])
        for start in range(0, A.shape[0] if A.shape[1] else 0, BLOCK_ROWS):  # blocks bound the dense n x rows array
            hat[start:start + BLOCK_ROWS] = quad(A[start:start + BLOCK_ROWS].T.toarray())
        for name, c in components.items():
            out[name] = _component(b, c, float(np.sum(hat[c.rows])))
        return out
    rng = np.random.default_rng(seed)
    probes = []
    for name, c in components.items():  # the probes drawn group by group, as before: the same estimate
        Z = rng.choice([-1.0, 1.0], size=(len(c.rows), PROBES))
        probes.append(np.asarray(A[c.rows].T @ Z))
    forms = quad(np.hstack(probes)) if probes else np.zeros(0)
    for k, (name, c) in enumerate(components.items()):
        trace = float(np.mean(forms[k * PROBES:(k + 1) * PROBES]))
        out[name] = _component(b, c, trace)
    return out


def _lu_solve_quadratic_forms(normal: NormalSystem):
    return lambda Y: np.sum(Y * normal.solve(Y), axis=0)


def _component(b: np.ndarray, c: Component, trace: float) -> ComponentEstimate:
    omega = float(np.sum(b[c.rows] ** 2))
    r = float(c.dof - trace)
    return ComponentEstimate(omega, r, omega / r if r > 0 else None)
