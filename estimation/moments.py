"""The exact moment engine of generator EDMD's sufficient statistics (product polynomials).

For product-polynomial dictionaries (:class:`~estimation.dictionaries.ProductDictionary`) every
product ``psi_i psi_k`` and ``(d_l psi_i) psi_k`` is a polynomial of total degree <= 2d, so the
sums of :mod:`estimation.statistics` are linear maps of the weighted moments of one basis of
the degree-2d polynomials (Chebyshev-U products over the total-degree triangle; the module
docstring of :mod:`estimation.statistics` gives the counts). :class:`MomentEngine` computes
them in small GEMMs over preallocated, aligned buffers.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import as_strided

from estimation.dictionaries import Dictionary, ProductDictionary

_MOMENT_TENSOR_LIMIT = 5e7  # max entries of the moment contraction; above it use "direct"
_BUFFER_BYTES = 6 * 2**20  # product rows (R x samples, float64) formed at once ...
_MIN_ROWS = 4096  # ... but at least this many samples (measured best for d = 8 and 16)
_SMALL_GEMM = 10**6  # M N K up to which OpenBLAS uses its small-matrix GEMM (measured)
_GEMM_ROWS = 160  # product rows per GEMM call (with the K-slice: a small-matrix GEMM)

__all__ = ["MomentEngine"]


class MomentEngine:
    """Exact moment-based accumulation for :class:`ProductDictionary` dictionaries.

    Moment basis: the total-degree-2d products ``phi_l(x) = prod_k U_{l_k}(s_k)`` of Chebyshev
    polynomials of the second kind in the box coordinates ``s = 2 (x - lo) / w - 1`` (the
    degree-2d triangle, not the full (2d + 1)^n grid); ``U_{l+1} = 2 s U_l - U_{l-1}`` costs two
    operations per degree. The 1-D linearisation coefficients of ``f_a f_b``, ``f_a' f_b`` and
    ``f_a`` in that basis come from the dictionary's own ``univariate_tables``, interpolated at
    2d + 1 Gauss-Legendre nodes (exact for degree <= 2d), so the engine knows nothing about the
    family. Measured rounding error of G against an extended-precision reference: 1e-15 to
    1e-14 relative (the direct engine: ~3e-16); a Gauss-projection linearisation or Legendre
    moments were 3-10x worse.

    Per block of samples, all in preallocated buffers: the 1-D tables by the three-term
    recurrence, written straight into the product buffer (n <= 2); the weights (rows, nw); the
    remaining product rows by at most 2d + 1 broadcast products per dimension; then
    ``mom += Phi C`` by GEMMs over K-slices sized for OpenBLAS's small-matrix kernels.
    """

    def __init__(self, dictionary: ProductDictionary, n_inputs: int, block_rows: int) -> None:
        self.dictionary = dictionary
        idx = np.asarray(dictionary.indices, dtype=np.int64)
        self.indices = idx
        self.n = idx.shape[1]
        self.m = n_inputs
        self.degree = int(idx.sum(axis=1).max())
        self.L = 2 * self.degree + 1
        box = dictionary.box
        self._scale = 4.0 / box.widths  # 2 s = scale x + shift, s in [-1, 1] on the box
        self._shift = -4.0 * box.lo_array / box.widths - 2.0
        m1 = n_inputs + 1
        self.pairs = [(a, b) for a in range(m1) for b in range(a, m1)]
        self.T, self.Td, self.E = self._linearization()
        self.tri, self._keep, self._levels = _product_plan(self.n, self.degree)
        Rf = self.tri.shape[0]
        # one sample block: tables, weights and all product rows live in preallocated buffers
        self.rows = int(min(block_rows, max(_MIN_ROWS, _BUFFER_BYTES // (8 * Rf))))
        # every buffer row starts on a 64-byte line (width a multiple of 8 doubles, aligned
        # base): numpy's AVX-512 loops ran the products 1.4x faster than on unaligned rows
        B = -(-self.rows // 8) * 8
        self._buf = _aligned_empty((Rf, B))  # the product rows phi (sample-fast), order of tri
        self._w = _aligned_empty((B, self.n_weights))  # weights, sample-major (add_moments) ...
        self._wt = _aligned_empty((self.n_weights, B))  # ... formed weight-major, transposed
        self._wt[0] = 1.0  # w_0 w_0 = 1, never overwritten
        n, L = self.n, self.L
        if n <= 2:  # the tables are rows of the product buffer itself
            self._tab = self._buf[: n * L].reshape(n, L, B)
        else:
            self._tab = _aligned_empty((n, L, B))
        self._tab[:, 0] = 1.0  # U_0 = 1, never overwritten
        self._lv = [_aligned_empty((lv.rows, B)) for lv in self._levels[:-1]]
        self._lv_graded = [_aligned_empty((lv.rows, B)) for lv in self._levels[:-2]]
        gemm_rows = min(Rf, _GEMM_ROWS)
        k_slice = _SMALL_GEMM // (gemm_rows * self.n_weights)
        self._k_slice = max(k_slice // 8 * 8, 64)  # K-slices start on 64-byte lines too
        self._plans: dict[int, _BlockPlan] = {}

    @property
    def n_weights(self) -> int:
        return len(self.pairs) + self.n * (self.m + 1)

    @property
    def n_moments(self) -> int:
        """Rows of the moment accumulator (R, plus one duplicate of phi_0 for n >= 2)."""
        return self.tri.shape[0]

    @staticmethod
    def applies(dictionary: Dictionary, n_inputs: int) -> bool:
        """Whether the engine can run: a product dictionary of moderate size."""
        if not isinstance(dictionary, ProductDictionary):
            return False
        idx = np.asarray(dictionary.indices)
        n, d = idx.shape[1], int(idx.sum(axis=1).max())
        m1 = n_inputs + 1
        nw = m1 * (m1 + 1) // 2 + n * m1
        size = nw * float(np.prod((idx.max(axis=0) + 1.0) ** 2)) * (2 * d + 1)
        return size <= _MOMENT_TENSOR_LIMIT

    @staticmethod
    def pays_off(dictionary: Dictionary, n_inputs: int) -> bool:
        """Whether it is cheaper than the direct engine (multiply-adds per sample: the GEMM
        nw R plus the products R, against the direct GEMMs)."""
        idx = np.asarray(dictionary.indices)
        n, D, d = idx.shape[1], idx.shape[0], int(idx.sum(axis=1).max())
        m1 = n_inputs + 1
        nw = m1 * (m1 + 1) // 2 + n * m1
        R = math.comb(2 * d + n, n)
        return (nw + 1) * R < (m1 * m1 / 2 + m1) * D * D

    def _linearization(self) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
        """Per dimension: coefficients (a, b, l) of f_a f_b, f_a' f_b; (a, l) of f_a in U_l."""
        L, n = self.L, self.n
        s = np.polynomial.legendre.leggauss(L)[0]  # L interpolation nodes in (-1, 1)
        box = self.dictionary.box
        Xn = box.lo_array + 0.5 * (s[:, None] + 1.0) * box.widths  # (L, n) nodes
        V, dV = self.dictionary.univariate_tables(Xn)
        # coefficients c of a degree <= 2d polynomial p in U_0..U_{2d}: c @ U(nodes) = p(nodes)
        C = np.linalg.inv(_chebyshev_u_rows(s, L))  # c = p(nodes) @ C
        T, Td, E = [], [], []
        for k in range(n):
            dk = int(self.indices[:, k].max())
            v, dv = V[:, k, : dk + 1], dV[:, k, : dk + 1]
            a = np.arange(dk + 1)
            l_ = np.arange(L)
            deg = a[:, None, None] + a[None, :, None]  # degree of f_a f_b
            t = np.einsum("qa,qb,ql->abl", v, v, C)
            td = np.einsum("qa,qb,ql->abl", dv, v, C)
            t[l_[None, None, :] > deg] = 0.0  # exact zeros (rounding otherwise)
            td[l_[None, None, :] > deg - 1] = 0.0
            e = v.T @ C
            e[l_[None, :] > a[:, None]] = 0.0
            T.append(t)
            Td.append(td)
            E.append(e)
        return T, Td, E

    # -- per block ---------------------------------------------------------------------------
    def add_moments(self, mom: np.ndarray, X: np.ndarray, U: np.ndarray, Xdot: np.ndarray) -> None:
        """``mom (Rf, nw) += sum_k phi(x_k) C[k]^T`` over all rows, in equal sample blocks.

        Layout: product rows (Rf, rows) are sample-fast (cheap broadcast products), weights
        (rows, nw) sample-major, so each GEMM is ``(rows_P x K) @ (K x nw)``; it runs over
        K-slices small enough for OpenBLAS's unpacked small-matrix kernels (measured 1.3x
        faster than one large GEMM of this shape), all equal slices of a block in one stacked
        ``matmul`` (then summed), the remainder in one more. All the views a block needs are
        built once per block size (:meth:`_plan`; numpy's per-call overhead was about a tenth
        of the time).
        """
        for _, _, plan in self._blocks(X, U, Xdot):
            for (r0, r1), a, c, out, a_tail, c_tail in plan.gemm:
                if out is not None:  # the equal K-slices in one stacked call
                    np.matmul(a, c, out=out)
                    mom[r0:r1] += out.sum(axis=0)
                if a_tail is not None:
                    mom[r0:r1] += a_tail @ c_tail

    def add_segment_moments(
        self,
        out: np.ndarray,
        X: np.ndarray,
        U: np.ndarray,
        Xdot: np.ndarray,
        ends: np.ndarray,
        target: np.ndarray,
    ) -> None:
        """``out[target[k]] (Rf, nw) +=`` the moments of segment k, rows ``ends[k-1]:ends[k]``.

        The same blocks and buffers as :meth:`add_moments`; each segment's part of a block is
        one GEMM ``phi[:, a:b] @ w[a:b]`` (per-episode statistics for the episode bootstrap).
        """
        ends = np.asarray(ends, dtype=np.int64)
        starts = np.concatenate([[0], ends[:-1]])
        for s, r, plan in self._blocks(X, U, Xdot):
            phi, w = self._buf[:, :r], plan.w_sample_major
            for k in range(int(np.searchsorted(ends, s, side="right")), ends.size):
                a, b = max(int(starts[k]), s) - s, min(int(ends[k]), s + r) - s
                if a >= r:
                    break
                out[target[k]] += phi[:, a:b] @ w[a:b]

    def _blocks(self, X: np.ndarray, U: np.ndarray, Xdot: np.ndarray
                ) -> Iterator[tuple[int, int, _BlockPlan]]:
        """The equal sample blocks of the rows: ``(first row, rows, plan)`` once the block's
        product rows and weights are in the buffers (none for no rows)."""
        N = X.shape[0]
        if N == 0:
            return
        step = -(-N // -(-N // self.rows))
        for s in range(0, N, step):
            r = min(step, N - s)
            plan = self._plan(r)
            self._tables(plan, X[s:s + r])
            self._weights(plan, U[s:s + r], Xdot[s:s + r])
            self._products(plan)
            yield s, r, plan

    def _plan(self, r: int) -> _BlockPlan:
        """The views of the buffers for a block of ``r`` samples (cached per r)."""
        plan = self._plans.get(r)
        if plan is not None:
            return plan
        if len(self._plans) >= 4:  # a few block sizes per stream (the last block is shorter)
            self._plans.clear()
        t = self._tab[:, :, :r]
        recurrence = tuple((t[:, l], t[:, l + 1], t[:, l - 1]) for l in range(1, self.L - 1))
        m1, nG = self.m + 1, len(self.pairs)
        c = self._wt[:, :r]
        pairs, off = [], m1
        for a in range(1, m1):  # w_a w_b (b >= a): one broadcast product per a
            pairs.append((c[a:a + 1], c[a:m1], c[off:off + m1 - a]))
            off += m1 - a
        w_h = c[nG:].view()
        w_h.shape = (self.n, m1, r)  # xdot_l w_a (l-major); raises if it were not a view
        products = []
        if self.n >= 2:
            prev = self._tab[0, :, :r]
            last = len(self._levels) - 1
            for j, lv in enumerate(self._levels):
                tj = self._tab[j + 1, :, :r]
                out = (self._buf if j == last else self._lv[j])[:, :r]
                for src, cnt, width, dst in lv.blocks:
                    o = out[dst:dst + cnt * width].view()
                    o.shape = (cnt, width, r)  # raises if it were not a view
                    products.append(
                        ("mul", prev[src:src + cnt, None, :],
                         tj[None, lv.first:lv.first + width, :], o)
                    )
                if j < last:  # graded order for the next level; the last one lands in the buffer
                    graded = (self._buf[: lv.rows] if j == last - 1 else self._lv_graded[j])[:, :r]
                    products.append(("take", out[: lv.rows], lv.perm, graded))
                    prev = graded
            if self.n >= 3:  # the last table sits behind the previous products
                Rp = self._levels[-2].rows
                products.append(("copy", self._tab[-1, :, :r], None, self._buf[Rp:Rp + self.L, :r]))
        Rf, nw, ks = self._buf.shape[0], self.n_weights, self._k_slice
        n_k, k_tail = divmod(r, ks)
        gemm = []
        for r0 in range(0, Rf, _GEMM_ROWS):  # (rows, K) @ (K, nw) over stacked K-slices
            r1 = min(r0 + _GEMM_ROWS, Rf)
            a = c_ = out = None
            if n_k:
                b = self._buf[r0:r1]
                a = as_strided(b, (n_k, r1 - r0, ks), (ks * b.strides[1],) + b.strides,
                               writeable=False)
                c_ = as_strided(self._w, (n_k, ks, nw), (ks * self._w.strides[0],)
                                + self._w.strides, writeable=False)
                out = np.empty((n_k, r1 - r0, nw))
            tail = (self._buf[r0:r1, n_k * ks:r], self._w[n_k * ks:r]) if k_tail else (None, None)
            gemm.append(((r0, r1), a, c_, out) + tail)
        plan = _BlockPlan(
            t[:, 1], self._scale[:, None], self._shift[:, None], recurrence,
            c[1:m1], tuple(pairs), w_h, c[None, :m1], c.T, self._w[:r], tuple(products),
            tuple(gemm),
        )
        self._plans[r] = plan
        return plan

    def _tables(self, plan: _BlockPlan, X: np.ndarray) -> None:
        """Tables U_l(s_k) into ``self._tab[k, l, :rows]`` (all k at once, two ops per l)."""
        if self.L == 1:
            return
        u1 = plan.u1
        np.multiply(X.T, plan.scale, out=u1)
        np.add(u1, plan.shift, out=u1)
        for ul, nxt, before in plan.recurrence:  # U_{l+1} = 2 s U_l - U_{l-1}, U_1 = 2 s
            np.multiply(u1, ul, out=nxt)
            np.subtract(nxt, before, out=nxt)

    def _weights(self, plan: _BlockPlan, U: np.ndarray, Xdot: np.ndarray) -> None:
        """Weights into ``self._w[:rows]``: pairs w_a w_b (w_0 = 1 is preset), then xdot_l w_a
        (l-major). Formed weight-major (long contiguous rows, m + 2 calls), then transposed in
        one copy: measured 1.4x faster than writing the strided columns one by one."""
        plan.w_u[...] = U.T
        for w_a, w_b, out in plan.w_pairs:
            np.multiply(w_a, w_b, out=out)
        np.multiply(Xdot.T[:, None, :], plan.w_in, out=plan.w_h)
        plan.w_sample_major[...] = plan.w_weight_major_t

    def _products(self, plan: _BlockPlan) -> None:
        """Fill the product buffer with the moment-basis rows (order of ``self.tri``)."""
        for kind, a, b, out in plan.products:
            if kind == "mul":
                np.multiply(a, b, out=out)
            elif kind == "take":  # b: the permutation
                np.take(a, b, axis=0, out=out)
            else:
                out[...] = a

    # -- assembly ----------------------------------------------------------------------------
    def input_moments(self, mom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``sum u`` (m,) and ``sum u u^T`` (m, m): the weights w_a w_b against phi_0 = 1."""
        m = self.m
        su, suu = np.zeros(m), np.zeros((m, m))
        for p, (a, b) in enumerate(self.pairs):  # row 0 of the moments is phi_0
            if a == 0 and b > 0:
                su[b - 1] = mom[0, p]
            elif a > 0:
                suu[a - 1, b - 1] = suu[b - 1, a - 1] = mom[0, p]
        return su, suu

    def _full(self, mom: np.ndarray) -> np.ndarray:
        full = np.zeros((mom.shape[1],) + (self.L,) * self.n)
        full[(slice(None),) + tuple(self.tri[self._keep].T)] = mom[self._keep].T
        return full

    def _contract(self, full: np.ndarray, tensors: list[np.ndarray]) -> np.ndarray:
        """(w, L, .., L) moments -> (w, D, D) sums of products, with per-dimension tensors."""
        R = full
        for t in tensors:
            R = np.tensordot(R, t, axes=([1], [2]))  # consumes the next l axis, appends (a, b)
        sel = []
        for k in range(self.n):
            sel += [self.indices[:, k][:, None], self.indices[:, k][None, :]]
        return R[(slice(None),) + tuple(sel)]

    def statistics(self, mom: np.ndarray) -> tuple[np.ndarray, ...]:
        """Assemble G, H, Hx from summed moments (nw, R)."""
        D, n, m1 = self.indices.shape[0], self.n, self.m + 1
        P = D * m1
        nG = len(self.pairs)
        full = self._full(mom)
        blocks = self._contract(full[:nG], self.T)
        G = np.empty((P, P))
        for p, (a, b) in enumerate(self.pairs):
            G[a * D:(a + 1) * D, b * D:(b + 1) * D] = blocks[p]
            G[b * D:(b + 1) * D, a * D:(a + 1) * D] = blocks[p].T
        H = np.zeros((D, P))
        full_H = full[nG:]
        for l in range(n):
            tens = [self.Td[k] if k == l else self.T[k] for k in range(n)]
            hb = self._contract(full_H[l * m1:(l + 1) * m1], tens)  # (m1, D, D)
            for a in range(m1):
                H[:, a * D:(a + 1) * D] += hb[a]
        R = full_H
        for e in self.E:
            R = np.tensordot(R, e, axes=([1], [1]))  # consumes l_k, appends a_k
        Hx = R[(slice(None),) + tuple(self.indices.T)].reshape(n, P)
        return G, H, Hx


def _aligned_empty(shape: tuple[int, ...], align: int = 64) -> np.ndarray:
    """``np.empty(shape)`` (float64, C order) whose first element sits on an ``align``-byte
    boundary (numpy only guarantees 16)."""
    n = math.prod(shape)
    raw = np.empty(n + align // 8)
    start = (-raw.ctypes.data % align) // 8
    return raw[start:start + n].reshape(shape)


def _chebyshev_u_rows(s: np.ndarray, L: int) -> np.ndarray:
    """Chebyshev polynomials of the second kind: row l holds U_l at the points s, (L, len(s))."""
    U = np.empty((L, s.size))
    U[0] = 1.0
    if L > 1:
        U[1] = 2.0 * s
    for l in range(1, L - 1):
        U[l + 1] = 2.0 * s * U[l] - U[l - 1]
    return U


@dataclass(frozen=True)
class _BlockPlan:
    """Views of :class:`_MomentEngine`'s buffers for one block size (built once, reused)."""

    u1: np.ndarray  # U_1 rows of the tables (n, r)
    scale: np.ndarray
    shift: np.ndarray
    recurrence: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]  # (U_l, U_{l+1}, U_{l-1})
    w_u: np.ndarray  # weight-major rows w_1..w_m = u
    w_pairs: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]  # (w_a, w_{a..m}, out)
    w_h: np.ndarray  # (n, m + 1, r) view of the xdot_l w_a rows
    w_in: np.ndarray  # (1, m + 1, r) view of w = (1, u)
    w_weight_major_t: np.ndarray  # (r, nw) transposed view of the weight-major rows
    w_sample_major: np.ndarray  # (r, nw) the GEMM's weights
    # ("mul", a, b, out): out = a b; ("take", a, perm, out): out = a[perm]; ("copy", a, -, out)
    products: tuple[tuple[str, np.ndarray, np.ndarray | None, np.ndarray], ...]
    # (rows, Phi K-slices (k, rows, K), C K-slices (k, K, nw), out (k, rows, nw), tails or None)
    gemm: tuple[tuple[tuple[int, int], np.ndarray | None, np.ndarray | None, np.ndarray | None,
                      np.ndarray | None, np.ndarray | None], ...]


@dataclass(frozen=True)
class _Level:
    """One dimension j >= 2 of the product recursion, from the previous rows ``prev`` (graded).

    ``out[dst + i * width + b] = prev[src + i] * T_j[first + b]`` for each block
    ``(src, cnt, width, dst)``; ``rows`` counts them, ``perm`` reorders them graded for the
    next level. The last level writes behind ``[prev, T_j]`` in the product buffer and leaves
    out the factors equal to one (``b = 0``: ``prev`` itself; ``prev = 1``: ``T_j``).
    """

    rows: int
    first: int
    blocks: tuple[tuple[int, int, int, int], ...]  # (src, cnt, width, dst)
    perm: np.ndarray | None


def _product_plan(n: int, degree: int) -> tuple[np.ndarray, np.ndarray, list[_Level]]:
    """Rows of the product buffer and the recursion that fills them (see :class:`_Level`).

    Returns the multi-indices (Rf, n) of the buffer rows (total degree <= 2 degree), the rows
    to keep (for n >= 2 the row ``T_n[0]`` duplicates the constant), and the levels. Buffer
    order for n >= 2: ``[prev (graded products of dims 1..n-1), T_n[0..2d], formed]``. Rows of
    the previous level are grouped by total degree g, so each group multiplies the first
    ``2 degree - g + 1`` rows of the next table in one broadcast.
    """
    top = 2 * degree
    idx = np.arange(top + 1)[:, None]  # level 1: the 1-D table itself
    levels: list[_Level] = []
    keep = np.arange(top + 1)
    for j in range(1, n):
        last = j == n - 1
        first = 1 if last else 0
        g = idx.sum(axis=1)
        blocks, parts = [], []
        dst = idx.shape[0] + top + 1 if last else 0
        start = dst
        for gv in range(1 if last else 0, top + 1):
            rows = np.flatnonzero(g == gv)
            width = top - gv + 1 - first
            if rows.size == 0 or width == 0:
                continue
            src, cnt = int(rows[0]), rows.size
            blocks.append((src, cnt, width, dst))
            new = np.repeat(idx[rows], width, axis=0)
            parts.append(np.hstack([new, np.tile(np.arange(first, first + width), cnt)[:, None]]))
            dst += cnt * width
        formed = np.vstack(parts) if parts else np.zeros((0, j + 1), dtype=np.int64)
        if last:
            Rp = idx.shape[0]
            table = np.hstack([np.zeros((top + 1, j), dtype=np.int64),
                               np.arange(top + 1)[:, None]])
            idx = np.vstack([np.hstack([idx, np.zeros((Rp, 1), dtype=np.int64)]), table, formed])
            keep = np.delete(np.arange(idx.shape[0]), Rp)  # T_n[0] = prev[0] = 1
            levels.append(_Level(dst - start, first, tuple(blocks), None))
        else:
            perm = np.argsort(formed.sum(axis=1), kind="stable")
            idx = formed[perm]
            levels.append(_Level(formed.shape[0], first, tuple(blocks), perm))
    return idx, keep, levels
