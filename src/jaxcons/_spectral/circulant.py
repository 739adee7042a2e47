"""The i.i.d. threshold of a circulant network in `O(N D)`: the Fourier reduction of `T_tau`.

A network is *circulant* when relabelling node `i` as `i + 1 (mod N)` maps it to itself with its
parameters: its edges are `D` offsets `d`, each offset carrying the `N` edges `i - d -> i`
(`i = 0..N-1`) with one on-probability `q_d` and one weight `a_d` (a directed cycle: `D = 1`;
the complete graph: every offset). Then `T_tau` commutes with the cyclic shift `S -> P S P'`.
The Perron vector of `T_tau` is positive semidefinite (the operator preserves the cone), so its
average over the `N` shifts is a nonzero PSD eigenvector for the same eigenvalue: the spectral
radius is the radius of `T_tau` on circulant matrices. A circulant `S` is diagonal in the
Fourier basis, `S = F diag(s) F^*`, and there `T_tau` is a diagonal plus a rank-one map on the
`N - 1` coefficients `s_k`, `k = 1..N-1` (`J` removes `k = 0`):

- the mean part `W S W'` (`W = I - tau Lq`, a circulant) scales `s_k` by
  `a_k = |1 - tau lambda_k|^2 = 1 - tau g_k(tau)`, with `lambda_k = sum_d q_d a_d (1 - w^{-dk})`
  (`w = exp(2 pi i / N)`) and `g_k(tau) = 2 Re lambda_k - tau |lambda_k|^2`;
- the edge-variance diagonal `D(S)` of a circulant `S` is the same on every node,
  `sum_d v_d (2 S_00 - S_{d,0} - S_{0,d}) I` with `v_d = q_d (1 - q_d) a_d^2`, and
  `2 S_00 - S_{d,0} - S_{0,d} = (1/N) sum_k s_k beta_{k,d}`, `beta_{k,d} = 4 sin^2(pi k d / N)`:
  `tau^2 (1/N) sum_k beta_k s_k` added to every coefficient, `beta_k = sum_d v_d beta_{k,d}`.

So `rho(T_tau) = 1 + r`, `r` the largest root of the secular equation
`sum_k b_k / (r + c_k) = 1` (`b_k = tau^2 beta_k / N`, `c_k = tau g_k(tau)`), or
`1 - min_k c_k` where that is larger; and `rho < 1` iff every `g_k > 0` and
`H(tau) = (tau / N) sum_k beta_k / g_k(tau) < 1`. `H` increases strictly on
`(0, tau_max)`, `tau_max = min_k 2 Re lambda_k / |lambda_k|^2` (where the mean part itself loses
stability), so `tau_dagger` is the root of `H = 1` there, or `tau_max` when `H` stays below 1.
On a directed cycle with one `q` (unit weights) `beta_k / g_k` is the same for every `k`, and
`tau_dagger = N / (N - 1 + q)` in closed form. The right Perron vector is the circulant with
`s_k = 1 / (r + c_k)`, the left one (of the adjoint) `s_k = b_k / (r + c_k)` (`J` itself on a
directed cycle).

Every sine is taken of the reduced phase `(k d mod N) / N`, and `g_k` is formed from
`Re lambda_k` and `|lambda_k|^2` directly (never as `1 - a_k`), so no value near 1 is
differenced: `r` and `H - 1` are accurate to rounding.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import Float
from scipy.optimize import brentq

#: numbers per block of the Fourier sums (offsets times modes): their memory bound
OFFSET_BLOCK_NUMBERS = 1 << 20
#: relative tolerance of the scalar root finds (a few units of float64 rounding)
_RTOL = 4.0 * np.finfo(np.float64).eps
_XTOL = float(np.finfo(np.float64).tiny)  # normal: XLA's callbacks flush subnormals to 0


class CirculantIID:
    """The Fourier-reduced i.i.d. operator of a circulant network (see the module docstring).

    **Arguments:** `n` nodes; `offsets`, `q`, `w`: shape `(D,)`, each offset `d` in `1..n-1`
    with its on-probability and weight.

    **Attributes:** `num_offsets` (`D`); `re`, `mod2`, `beta`: shape `(n - 1,)`,
    `Re lambda_k`, `|lambda_k|^2` and `beta_k` for `k = 1..n-1`; `tau_max` (see the module
    docstring).
    """

    def __init__(self, n: int, offsets, q, w):
        self.n = int(n)
        d = np.asarray(offsets, np.int64)
        self.num_offsets = int(d.size)
        m = np.asarray(q, np.float64) * np.asarray(w, np.float64)  # mean rate of an offset
        v = np.asarray(q, np.float64) * (1.0 - np.asarray(q, np.float64)) * np.asarray(w) ** 2
        k = np.arange(1, self.n, dtype=np.int64)
        re = np.zeros(self.n - 1)
        im = np.zeros(self.n - 1)
        beta = np.zeros(self.n - 1)
        block = max(1, OFFSET_BLOCK_NUMBERS // max(self.n, 1))
        for a in range(0, d.size, block):
            dd = d[a : a + block]
            phase = (np.outer(dd, k) % self.n) / self.n  # (block, n-1), in [0, 1)
            s2 = np.sin(np.pi * phase) ** 2  # 1 - cos(2 pi k d / N) = 2 sin^2(pi k d / N)
            re += 2.0 * (m[a : a + block] @ s2)
            im += m[a : a + block] @ np.sin(2.0 * np.pi * phase)
            beta += 4.0 * (v[a : a + block] @ s2)
        self.re, self.mod2, self.beta = re, re * re + im * im, beta
        with np.errstate(divide="ignore"):
            self.tau_max = float(np.min(2.0 * re / self.mod2))

    @property
    def stabilisable(self) -> bool:
        """Every `Re lambda_k > 0` (the offsets generate `Z_N` with positive rates)."""
        return bool(np.all(self.re > 0.0))

    def g(self, tau: float) -> Float[np.ndarray, " n-1"]:
        return 2.0 * self.re - tau * self.mod2

    def h(self, tau: float) -> float:
        """`H(tau) = (tau / N) sum_k beta_k / g_k(tau)` (`inf` past `tau_max`)."""
        g = self.g(tau)
        if not np.all(g > 0.0):
            return float("inf")
        return float(tau * np.sum(self.beta / g) / self.n)

    def threshold(self) -> tuple[float, int, str]:
        """`(tau_dagger, evaluations of H, which)`: `which` is `"secular"` (the root of
        `H = 1`) or `"mean"` (`tau_max`: `H <= 1` up to there)."""
        evals = [0]

        def f(tau):  # 1 / H - 1: decreasing, finite up to tau_max (where H has its pole)
            evals[0] += 1
            h = self.h(tau)
            return (1.0 / h if h > 0.0 else np.inf) - 1.0

        top = self.tau_max
        if np.isfinite(top):
            below = float(np.nextafter(top, 0.0))
            if f(below) >= 0.0:
                return top, evals[0], "mean"
            lo = 0.5 * top
        else:  # |lambda_k|^2 underflows (rates near 0): no finite bound from the mean part
            below = 1.0
            while f(below) > 0.0:
                below *= 2.0
            lo = 0.5 * below
        while f(lo) <= 0.0:  # H(tau) -> 0 as tau -> 0
            lo *= 0.5
        tau = brentq(f, lo, below, xtol=_XTOL, rtol=_RTOL, maxiter=400)
        return float(tau), evals[0], "secular"

    def _secular(self, tau: float):
        """`(b, c, s)`: the secular equation's `b_k`, `c_k` divided by `s = max |c_k|` (it is
        homogeneous: its root scales with them), so the root find runs on numbers of order 1
        whatever the edge probabilities (near 0, `b` and `c` are of their order)."""
        b = tau * tau * self.beta / self.n
        c = tau * self.g(tau)
        s = float(np.max(np.abs(c)))
        s = s if s > 0.0 else 1.0
        return b / s, c / s, s

    def rho_minus_one(self, tau: float) -> float:
        """`rho(T_tau) - 1` without cancellation (see `scaled_rho_minus_one`)."""
        r, s = self.scaled_rho_minus_one(tau)
        return r * s

    def scaled_rho_minus_one(self, tau: float) -> tuple[float, float]:
        """`(r / s, s)`: `r = rho(T_tau) - 1`, the largest root `r > -min c` of
        `phi(r) = sum_k b_k / (r + c_k) = 1` (or `-min c` where `phi` stays below 1 there),
        computed on the equation scaled by `s` (`r / s` has the sign of `r` even where `r`
        itself is below the float64 range)."""
        b, c, s = self._secular(tau)
        return self._root(b, c), s

    def _root(self, b, c) -> float:
        cmin = float(np.min(c))
        total = float(np.sum(b))
        at = c == cmin
        if total == 0.0:
            return -cmin
        if not np.any(b[at] > 0.0) and np.sum(b[~at] / (c[~at] - cmin)) <= 1.0:
            return -cmin  # no pole at -min c and phi <= 1 there: a_k itself is the radius

        def phi(r):
            return float(np.sum(b / (r + c))) - 1.0

        hi = total - cmin  # phi(hi) <= sum b / (hi + min c) - 1 = 0
        gap = hi + cmin
        while phi(-cmin + gap) <= 0.0 and gap > 0.0:  # a point left of the root
            gap *= 0.5
        if gap == 0.0:
            return -cmin
        return float(brentq(phi, -cmin + gap, hi, xtol=_XTOL, rtol=_RTOL, maxiter=400))

    def rho(self, tau: float) -> float:
        return 1.0 + self.rho_minus_one(tau)

    def vectors(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """`(U, V)`: the left and right Perron vectors of `T_tau` as `(n, n)` circulant
        matrices (each with unit Frobenius norm)."""
        from scipy.linalg import circulant

        b, c, _ = self._secular(tau)
        r = self._root(b, c)
        out = []
        for s in (b / (r + c), 1.0 / (r + c)):
            coef = np.concatenate([[0.0], s])
            col = np.fft.ifft(coef).real  # S_{m,0} = (1/N) sum_k s_k w^{mk}
            M = circulant(col)
            out.append(M / np.linalg.norm(M))
        return out[0], out[1]


def circulant_offsets(n: int, src, dst, w, q):
    """`(offsets, q, w)` per offset where the i.i.d. network is circulant (every offset
    `d = dst - src mod n` carries exactly one edge into each node, all with the same `q` and
    weight, and no self-loops), else `None`. `O(|E| log |E|)`; a function of the arguments."""
    src = np.asarray(src, np.int64)
    dst = np.asarray(dst, np.int64)
    w = np.asarray(w, np.float64)
    q = np.asarray(q, np.float64)
    E = src.size
    if n < 2 or E == 0 or E % n:
        return None
    d = (dst - src) % n
    if np.any(d == 0):
        return None
    order = np.lexsort((dst, d))
    d, dst, w, q = d[order], dst[order], w[order], q[order]
    D = E // n
    d2 = d.reshape(D, n)
    if not np.all(d2 == d2[:, :1]):
        return None
    if not np.all(dst.reshape(D, n) == np.arange(n)):
        return None
    w2, q2 = w.reshape(D, n), q.reshape(D, n)
    if not (np.all(w2 == w2[:, :1]) and np.all(q2 == q2[:, :1])):
        return None
    offsets = d2[:, 0]
    if np.unique(offsets).size != D:
        return None
    return offsets, q2[:, 0].copy(), w2[:, 0].copy()


def circulant_core(core) -> CirculantIID | None:
    """The Fourier-reduced operator of an `IIDCore` whose network is circulant and whose
    rates make every Fourier mode decay (`Re lambda_k > 0`), else `None`."""
    prm = core.prm
    found = circulant_offsets(prm.n, prm.src, prm.dst, prm.w, prm.q)
    if found is None:
        return None
    c = CirculantIID(prm.n, *found)
    return c if c.stabilisable else None
