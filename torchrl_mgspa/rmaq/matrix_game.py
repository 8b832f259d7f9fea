"""Exact zero-sum matrix games: HiGHS linear program plus a certified warm start.

The stage games of RMAQ are solved thousands of times with payoffs that change in one entry per
step, so the optimal supports rarely change. :class:`MatrixGameSolver` first re-solves the square
indifference system on the previous supports and accepts it only when the duality gap, computed
from scratch against every pure strategy of both players, is below tolerance; otherwise it calls
``scipy.optimize.linprog(method="highs")``. Every returned solution is therefore certified by its
gap, whichever path produced it (scipy has no warm-started LP interface, which is why this exists).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linprog

__all__ = ["MatrixGameSolution", "MatrixGameSolver", "solve_matrix_game"]

# HiGHS itself, through its pybind11 bindings: the public ``highspy`` package when installed, else
# the copy scipy ships (the same module, which ``linprog(method="highs")`` drives). For these tiny
# LPs (about 8 x 16) ``linprog`` spends most of its time validating its options, not solving; the
# direct call skips that, which is what makes a 7500-step run take seconds. Any failure falls back
# to ``linprog``.
try:  # pragma: no cover - depends on the environment
    import highspy as _HIGHS_MOD  # type: ignore[import-not-found]

    _HIGHS = (_HIGHS_MOD.Highs, _HIGHS_MOD.HighsLp, _HIGHS_MOD.MatrixFormat, _HIGHS_MOD.HighsModelStatus)
except Exception:  # pragma: no cover
    try:
        import scipy.optimize._highspy._core as _HIGHS_MOD  # type: ignore[import-not-found]

        _HIGHS = (_HIGHS_MOD._Highs, _HIGHS_MOD.HighsLp, _HIGHS_MOD.MatrixFormat, _HIGHS_MOD.HighsModelStatus)
    except Exception:
        _HIGHS = None


def _lp_matrix(H: np.ndarray) -> np.ndarray:
    """Constraint matrix of ``max t s.t. t <= (H x)_r, sum x = 1``: rows ``[-H | 1]`` and ``[1 | 0]``."""
    m, k = H.shape
    A = np.zeros((m + 1, k + 1))
    A[:m, :k] = -H
    A[:m, k] = 1.0
    A[m, :k] = 1.0
    return A


def _solve_linprog(H: np.ndarray, method: str = "highs") -> tuple[np.ndarray, np.ndarray]:
    m, k = H.shape
    A = _lp_matrix(H)
    c = np.zeros(k + 1)
    c[-1] = -1.0
    res = linprog(
        c, A_ub=A[:m], b_ub=np.zeros(m), A_eq=A[m:], b_eq=[1.0], bounds=[(0, None)] * k + [(None, None)], method=method
    )
    if res.status != 0:
        raise RuntimeError(f"HiGHS failed on a zero-sum matrix game ({H.shape}): {res.message}")
    x = np.clip(res.x[:k], 0, None)
    y = np.clip(-res.ineqlin.marginals, 0, None)
    return x / x.sum(), y / y.sum()


_INSTANCE: list = []


def _highs_instance():
    # one HiGHS object per process, reused (creating one costs about as much as solving these LPs)
    if not _INSTANCE:
        h = _HIGHS[0]()
        h.setOptionValue("output_flag", False)
        h.setOptionValue("presolve", "off")
        _INSTANCE.append(h)
    return _INSTANCE[0]


def _solve_highs_direct(H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Highs, HighsLp, MatrixFormat, ModelStatus = _HIGHS
    m, k = H.shape
    A = _lp_matrix(H)
    lp = HighsLp()
    lp.num_col_ = k + 1
    lp.num_row_ = m + 1
    lp.col_cost_ = np.r_[np.zeros(k), -1.0]
    lp.col_lower_ = np.r_[np.zeros(k), -np.inf]
    lp.col_upper_ = np.full(k + 1, np.inf)
    lp.row_lower_ = np.r_[np.full(m, -np.inf), 1.0]
    lp.row_upper_ = np.r_[np.zeros(m), 1.0]
    cols, rows = np.nonzero(A.T)  # column-major order
    lp.a_matrix_.format_ = MatrixFormat.kColwise
    lp.a_matrix_.num_col_ = k + 1
    lp.a_matrix_.num_row_ = m + 1
    lp.a_matrix_.start_ = np.r_[0, np.cumsum(np.bincount(cols, minlength=k + 1))].astype(np.int32)
    lp.a_matrix_.index_ = rows.astype(np.int32)
    lp.a_matrix_.value_ = A.T[cols, rows]
    h = _highs_instance()
    h.clearModel()
    h.passModel(lp)
    h.run()
    # A non-optimal status (HiGHS reports "Unknown" on some near-degenerate games) is not fatal by
    # itself: whatever primal/dual pair comes back is only used if the caller's duality-gap check
    # passes; otherwise the next solver path is tried.
    sol = h.getSolution()
    x = np.clip(np.asarray(sol.col_value, dtype=float)[:k], 0, None)
    y = np.clip(-np.asarray(sol.row_dual, dtype=float)[:m], 0, None)
    if x.shape != (k,) or y.shape != (m,) or not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))) or x.sum() <= 0 or y.sum() <= 0:
        raise RuntimeError(f"HiGHS status {h.modelStatusToString(h.getModelStatus())}, no usable solution")
    return x / x.sum(), y / y.sum()


@dataclass(frozen=True)
class MatrixGameSolution:
    """Equilibrium of the zero-sum game ``max_x min_y yᵀ H x`` (x: columns, maximiser).

    Attributes:
        x: maximiser's mixed strategy over columns.
        y: minimiser's mixed strategy over rows.
        value: ``min_r (H x)_r`` (the value the maximiser guarantees).
        gap: ``max_k (yᵀ H)_k − min_r (H x)_r >= 0``; zero at an exact equilibrium.
        from_lp: whether HiGHS was called (False: warm start accepted).
    """

    x: np.ndarray
    y: np.ndarray
    value: float
    gap: float
    from_lp: bool


def _gap(H: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    lower = float((H @ x).min())
    upper = float((y @ H).max())
    return lower, upper - lower


def solve_matrix_game(H: np.ndarray) -> MatrixGameSolution:
    """Solve ``max_x min_y yᵀ H x`` exactly with HiGHS (no warm start).

    Examples:
        >>> sol = solve_matrix_game(np.array([[1.0, -1.0], [-1.0, 1.0]]))  # matching pennies
        >>> np.round(sol.x, 6).tolist(), round(sol.value, 9), sol.gap < 1e-9
        ([0.5, 0.5], 0.0, True)
    """
    return MatrixGameSolver().solve(H)


class MatrixGameSolver:
    """Repeated exact solves of zero-sum matrix games, warm-started on the last supports.

    Args:
        tol: accepted duality gap, relative to ``max(1, max|H|)``.
    """

    def __init__(self, *, tol: float = 1e-9) -> None:
        if not (tol > 0):
            raise ValueError(f"tol must be > 0, got {tol!r}")
        self.tol = tol
        self._support: tuple[np.ndarray, np.ndarray] | None = None  # original row / column indices
        self._support_red: tuple[np.ndarray, np.ndarray] | None = None
        self._proj: np.ndarray | None = None
        self._calls = 0
        self._last_hit = False
        self.lp_errors: list = []
        self.lp_calls = 0
        self.warm_hits = 0

    def _lp(self, H: np.ndarray) -> list:
        """Candidate ``(x, y)`` pairs, lazily, from HiGHS through several paths (checked by the caller)."""
        self.lp_calls += 1
        # an affine rescaling leaves the optimal strategies unchanged and keeps HiGHS well conditioned
        # (the Q-tables reach ~50 while the decisive differences are ~1e-3)
        lo, hi = float(H.min()), float(H.max())
        Hn = (H - lo) / (hi - lo) if hi > lo else np.zeros_like(H)
        paths = [lambda: _solve_linprog(Hn), lambda: _solve_linprog(Hn, "highs-ipm")]
        if _HIGHS is not None:
            paths.insert(0, lambda: _solve_highs_direct(Hn))
        errors = []
        for path in paths:
            try:
                yield path()
            except Exception as err:  # noqa: BLE001 - try the next path, report all if none works
                errors.append(str(err))
        self.lp_errors = errors

    def _warm(self, H: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        # Re-solve the indifference conditions on the last supports (mapped into the reduced game).
        # Supports of different sizes (degenerate games) are handled by least squares; any candidate
        # is only accepted after the full duality-gap check in solve().
        rows, cols = self._support_red
        sub = H[np.ix_(rows, cols)]
        xs = self._indifferent(sub)
        ys = self._indifferent(sub.T)
        if xs is None or ys is None:
            return None
        x = np.zeros(H.shape[1])
        y = np.zeros(H.shape[0])
        x[cols] = xs
        y[rows] = ys
        return x, y

    @staticmethod
    def _indifferent(sub: np.ndarray) -> np.ndarray | None:
        """A distribution z on the columns of ``sub`` with ``sub @ z`` constant, or None."""
        m, n = sub.shape
        A = np.zeros((m + 1, n + 1))
        A[:m, :n] = sub
        A[:m, n] = -1.0
        A[m, :n] = 1.0
        rhs = np.zeros(m + 1)
        rhs[m] = 1.0
        if m == n:
            try:
                z = np.linalg.solve(A, rhs)[:n]
            except np.linalg.LinAlgError:
                z = np.linalg.lstsq(A, rhs, rcond=None)[0][:n]
        else:
            z = np.linalg.lstsq(A, rhs, rcond=None)[0][:n]
        if not np.all(np.isfinite(z)) or z.min() < -1e-12:
            return None
        z = np.clip(z, 0, None)
        total = z.sum()
        return z / total if total > 0 else None

    def solve(self, H: np.ndarray) -> MatrixGameSolution:
        """Solve ``max_x min_y yᵀ H x``; the answer's gap is always checked on the full ``H``."""
        H = np.asarray(H, dtype=float)
        if H.ndim != 2 or H.size == 0 or not np.all(np.isfinite(H)):
            raise ValueError(f"H must be a finite non-empty 2-D array, got shape {H.shape}")
        scale = max(1.0, float(np.abs(H).max()))
        tol = self.tol * scale
        # Identical rows / columns (common: team policies that differ only on observations a state
        # cannot produce) make the LP degenerate and the supports unstable, so the reduced game is
        # solved. Duplicates are found by hashing (a random projection); a false merge could only
        # produce a wrong candidate, which the gap check on the full H rejects (then: LP on full H).
        cols, col_inv = _dedupe(self._rk(H.shape[0]) @ H)
        rows, row_inv = _dedupe(H[:, cols] @ self._rk(len(cols)))
        Hr = H[np.ix_(rows, cols)]
        candidates = []
        # try the warm start after a hit, else every 4th call (a miss costs about half an LP)
        self._calls += 1
        if self._support is not None and (self._last_hit or self._calls % 4 == 0):
            r_orig, c_orig = self._support
            if len(r_orig) and len(c_orig) and r_orig.max() < H.shape[0] and c_orig.max() < H.shape[1]:
                self._support_red = (np.unique(row_inv[r_orig]), np.unique(col_inv[c_orig]))
                warm = self._warm(Hr)
                if warm is not None:
                    candidates.append(("warm", warm, rows, cols))
        attempts = []
        if candidates:
            attempts.append(("warm", iter([candidates[0][1]]), rows, cols))
        attempts.append(("reduced", self._lp(Hr), rows, cols))
        attempts.append(("full", self._lp(H), np.arange(H.shape[0]), np.arange(H.shape[1])))
        best_gap = np.inf
        for attempt, gen, rr, cc in attempts:
            for x, y in gen:
                x_full = np.zeros(H.shape[1])
                y_full = np.zeros(H.shape[0])
                x_full[cc] = x
                y_full[rr] = y
                lower, gap = _gap(H, x_full, y_full)
                best_gap = min(best_gap, gap)
                if attempt == "warm":
                    self._last_hit = gap <= tol
                if gap <= (tol if attempt == "warm" else max(tol, 1e-7 * scale)):
                    if attempt == "warm":
                        self.warm_hits += 1
                    self._support = (np.flatnonzero(y_full > 1e-12), np.flatnonzero(x_full > 1e-12))
                    return MatrixGameSolution(x_full, y_full, lower, gap, attempt != "warm")
        raise RuntimeError(
            f"no HiGHS path gave a zero-sum solution with duality gap <= {max(tol, 1e-7 * scale):.3g} "
            f"(best {best_gap:.3g}) on a {H.shape} game"
        )

    def _rk(self, n: int) -> np.ndarray:
        if self._proj is None or len(self._proj) < n:
            self._proj = np.random.default_rng(12345).random(max(n, 64)) + 0.5
        return self._proj[:n]


def _dedupe(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the first occurrence of every distinct key, and each entry's class index."""
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return first, inverse.ravel()
