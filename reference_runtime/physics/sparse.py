"""A sparse matrix with a fixed pattern assembled from dense sub-blocks, for OSQP's in-place updates.

OSQP is set up once with the largest pattern the problem can ever need; each frame only the
values change (`update(Px=..., Ax=...)`). Entries that happen to be zero in a frame stay in the
pattern as explicit zeros, so the factorisation's structure never changes.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class BlockPattern:
    """Register dense blocks (row indices x column indices), then build a CSC matrix and fill its data."""

    def __init__(self, shape: tuple[int, int], upper_triangular: bool = False):
        self.shape = shape
        self.upper_triangular = upper_triangular
        self._rows: list[np.ndarray] = []
        self._cols: list[np.ndarray] = []
        self._keep: list[np.ndarray] = []
        self._sizes: list[int] = []
        self._order: np.ndarray | None = None

    def add(self, rows, cols) -> int:
        """Register the block rows x cols; returns its handle. Its values come as a (len(rows), len(cols)) array."""
        rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        keep = (rr <= cc).ravel() if self.upper_triangular else np.ones(rr.size, dtype=bool)
        self._rows.append(rr.ravel()[keep])
        self._cols.append(cc.ravel()[keep])
        self._keep.append(keep)
        self._sizes.append(int(keep.sum()))
        return len(self._sizes) - 1

    def add_entries(self, rows, cols) -> int:
        """Register individual entries (rows[i], cols[i]); their values come as a flat array."""
        rows, cols = np.asarray(rows, dtype=np.int64), np.asarray(cols, dtype=np.int64)
        keep = rows <= cols if self.upper_triangular else np.ones(rows.size, dtype=bool)
        if not keep.all():
            raise ValueError("entries below the diagonal of an upper-triangular pattern")
        self._rows.append(rows)
        self._cols.append(cols)
        self._keep.append(keep)
        self._sizes.append(rows.size)
        return len(self._sizes) - 1

    def build(self) -> sp.csc_matrix:
        rows, cols = np.concatenate(self._rows), np.concatenate(self._cols)
        linear = cols * self.shape[0] + rows
        if np.unique(linear).size != linear.size:
            raise ValueError("overlapping blocks in the sparsity pattern")
        self._order = np.lexsort((rows, cols))
        self._starts = np.concatenate([[0], np.cumsum(self._sizes)])
        self._values = np.zeros(rows.size)
        matrix = sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=self.shape)
        matrix.sort_indices()
        # scipy sorts the same way as lexsort by (col, row), so data[k] belongs to entry order[k]
        expected_rows = rows[self._order]
        if not np.array_equal(matrix.indices, expected_rows):
            raise AssertionError("CSC ordering mismatch")
        return matrix

    @property
    def nnz(self) -> int:
        return int(self._starts[-1])

    def set(self, handle: int, values) -> None:
        values = np.asarray(values, dtype=np.float64).ravel()
        if values.size != self._keep[handle].size:
            raise ValueError(f"block {handle}: expected {self._keep[handle].size} values, got {values.size}")
        self._values[self._starts[handle]:self._starts[handle + 1]] = values[self._keep[handle]]

    def positions(self, handle: int) -> np.ndarray:
        """Where the values of `handle` (as set() takes them, below-diagonal ones left out) land in data()."""
        where = np.empty(self._order.size, dtype=np.int64)
        where[self._order] = np.arange(self._order.size)
        return where[self._starts[handle]:self._starts[handle + 1]]

    def data(self) -> np.ndarray:
        """The CSC data array for the values set so far."""
        return self._values[self._order]
