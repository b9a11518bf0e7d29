"""The normal matrix ``N = A^T A`` of a whitened, linearised graph, factorised once for every use.

The variance components (``variance.py``), the consider sensitivities (``consider.py``), the
identifiable and scale-free frames (``identifiable.py``) and the metric depth-scale covariances
(``graph._to_metric``) all need ``N^-1`` applied to something, at the same solution. One
``NormalSystem`` factorises ``N + 1e-12 I`` once (SuperLU in symmetric mode: a symmetric
fill-reducing ordering, no pivoting, so ``P N P^T = L U`` with ``U = D L^T``) and answers

* ``solve(rhs)``: ``N^-1 rhs``;
* ``quadratic_forms(Y)``: ``y^T N^-1 y`` for every column ``y`` of ``Y`` with one forward
  substitution, ``|D^-1/2 L^-1 P y|^2``: half the work of a solve, and all columns in one sparse
  triangular solve (SuperLU's own ``solve`` goes column by column: on 418 captures the variance
  components' 48 probes per group took 1.2 s a round that way, 0.17 s this way).

Where ``U``'s diagonal is not positive (a numerically singular ``N``), the quadratic forms fall
back to ``solve``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

REGULARISATION = 1e-12  # added to N's diagonal (as every user of N did before)


class NormalSystem:
    """``N = A^T A + 1e-12 I`` of a whitened system ``A`` (m x n, sparse), factorised once."""

    def __init__(self, A: sp.spmatrix):
        self.A = sp.csr_matrix(A)
        n = self.A.shape[1]
        self.n = n
        self._lu = None
        self._forward = None
        if n:
            N = (self.A.T @ self.A).tocsc() + REGULARISATION * sp.identity(n, format="csc")
            self._lu = spla.splu(N, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """``N^-1 rhs`` (a vector or an n x k array)."""
        rhs = np.asarray(rhs, dtype=float)
        if not self.n:
            return np.zeros_like(rhs)
        return self._lu.solve(rhs)

    def _triangular(self):
        """(L in CSR, P's row order, D) when ``U = D L^T`` can be used (D > 0), else None."""
        if self._forward is None:
            lu = self._lu
            d = lu.U.diagonal()
            ok = np.array_equal(lu.perm_r, lu.perm_c) and bool(np.all(d > 0))
            self._forward = (lu.L.tocsr(), lu.perm_r, d) if ok else False
        return self._forward or None

    def quadratic_forms(self, Y: np.ndarray) -> np.ndarray:
        """``y^T N^-1 y`` for each column ``y`` of ``Y`` (n x k); a k-vector."""
        Y = np.asarray(Y, dtype=float)
        if Y.ndim == 1:
            Y = Y[:, None]
        if not self.n or Y.shape[1] == 0:
            return np.zeros(Y.shape[1])
        tri = self._triangular()
        if tri is None:
            return np.sum(Y * self.solve(Y), axis=0)
        L, perm, d = tri
        Yp = np.empty_like(Y)
        Yp[perm] = Y  # P y
        V = spla.spsolve_triangular(L, Yp, lower=True, unit_diagonal=True)
        return np.sum(V * V / d[:, None], axis=0)
