"""The second-moment operators (docs/theory/mean-square.md) on the host, and their registry.

Host side: NumPy/SciPy, always float64, whatever `jax_enable_x64` says. Beside this module:
`params.py` (a model's parameters as arrays), `memory.py` (size checks), `geneig.py` and
`sylvester.py` (the i.i.d. generalized-eigenvalue form and its solvers), `compiled.py` (the
compiled Markov operator), `jax_apply.py` (the JAX forms, for the derivative rules only).

**i.i.d.** On `N x N` matrices `S`:
`T_tau(S) = J E[W S W'] J`, `E[W S W'] = S - tau (Lq S + S Lq') + tau^2 (Lq S Lq' + D(S))` with
`Lq = sum_e q_e L_e` (sparse) and the diagonal `D(S) = sum_e (q_e - q_e^2) L_e S L_e'`,
`(L_e S L_e')_{ii} = a_e^2 (S_ii - S_ij - S_ji + S_jj)` for `e = (j, i)`. One application costs
`O(N |E| + N^2)`; the `N^2 x N^2` matrix `E[W⊗W]` is formed only by `dense()`.

**Markov.** On arrays of shape `(2,)*E + (N, N)` (axis `e` is the state of edge `e`, 0 = off):
`T(Q)_{s'} = sum_s Pi[s, s'] J W_s Q_s W_s' J`, with `Pi = P_0 ⊗ ... ⊗ P_{E-1}` applied one edge
axis at a time (`O(E M N^2)`, `M = 2^E`), never formed, and `W_s Q` computed edge by edge.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .._errors import InputError, ModelError
from .._network import IIDModel, MarkovModel
from .._validate import check_range, concrete
from .basis import orthonormal_complement_of_ones
from .circulant import circulant_core
from .compiled import CompiledMarkov
from .eigensolve import DENSE_MAX, solve_radius
from .geneig import GenEigIID
from .iid_forward import IIDForward, auto_method
from .jax_apply import iid_apply_jax, markov_apply_jax
from .memory import check_iid_memory, check_markov_memory, markov_state_numbers
from .params import HostParams, _analysis_model, _project, centering, params_from_arrays


# ------------------------------------------------------------------------------------ params
def host_params(model, what: str = "the mean-square analysis") -> HostParams:
    """Read a model's parameters as float64 NumPy arrays (refuses traced values)."""
    model = _analysis_model(model)
    g = model.graph
    w, q, p = model.analysis_leaves()
    w, q = concrete(w), concrete(q)
    has_p = p is not None
    p = concrete(p) if has_p else None
    if w is None or q is None or (has_p and p is None):
        raise InputError(
            f"{what} got traced parameters (inside jit/grad/vmap): use the differentiable "
            "entry points (tau_dagger_value, spectral_radius_value, threshold_gradient) there"
        )
    return HostParams(
        analysis_core(model),
        g.n,
        tuple(g.edges),
        np.asarray(w, np.float64).copy(),
        np.asarray(q, np.float64).copy(),
        None if p is None else np.asarray(p, np.float64).copy(),
    )


class HostCore:
    """The host-side (NumPy float64) second-moment operator of one network model.

    A model type's core class is registered in `ANALYSIS_CORES` (`register_analysis_core`);
    everything the analysis needs to know about the model's operator is here, so the analysis
    never tests the model's type.

    **Class attributes:** `dense_max` (state size up to which `method="auto"` uses the dense
    matrix), `threshold_method` (the default root method of `tau_dagger`), `has_geneig`
    (whether the threshold has the generalized-eigenvalue form `1 / rho(A^{-1} B)`).

    **Methods:** `apply(X, tau)`, `adjoint(R, tau)`, `start()`, `dense(tau)`, `state_shape`,
    `check_memory(copies, max_bytes, what)`, `initial_state(S0, on_prob)`, `total(state)`,
    `state_shape_of(n, edges)` and `jax_apply(w, q, p, tau, X, n=, src=, dst=)` (static: the JAX
    form of `apply` for the derivative rules).
    """

    kind: str = ""  # a label for messages and metadata; never dispatched on
    dense_max: int = DENSE_MAX
    threshold_method: str = "brent"
    has_geneig: bool = False

    def __init__(self, prm: HostParams, pi: str = "edgewise"):
        raise NotImplementedError

    @classmethod
    def from_arrays(cls, n, edges, w, q, p):
        """A core from raw arrays (`p` ignored by models without one)."""
        return cls(params_from_arrays(cls, n, edges, w, q, p if cls.uses_p else None))

    uses_p: bool = False

    def memory_bytes(self, copies: int) -> int:
        return 8 * int(np.prod(self.state_shape)) * copies

    @classmethod
    def check_size(cls, n: int, num_edges: int, copies: int, max_bytes, what: str) -> int:
        """Raise `ProblemTooLargeError` unless `copies` states fit; returns the bytes needed."""
        raise NotImplementedError

    def check_memory(self, copies: int, max_bytes: int | None, what: str) -> int:
        return self.check_size(self.n, len(self.prm.edges), copies, max_bytes, what)


class IIDCore(HostCore):
    """Host-side i.i.d. second-moment maps for fixed `(q, a)`; `tau` is an argument."""

    kind = "iid"
    dense_max = DENSE_MAX
    has_geneig = True
    uses_p = False

    def __init__(self, prm: HostParams, pi: str = "edgewise"):
        self.prm = prm
        n, src, dst = prm.n, prm.src, prm.dst
        self.n, self.src, self.dst = n, src, dst
        qa = prm.q * prm.w
        deg = np.bincount(dst, weights=qa, minlength=n)
        lq = sp.coo_array((-qa, (dst, src)), shape=(n, n)).tocsr()
        self.Lq = (lq + sp.diags_array(deg)).tocsr()  # sparse (n, n)
        self.LqT = self.Lq.T.tocsr()
        self.c = prm.q - prm.q**2  # Bernoulli variances
        self.ca2 = self.c * prm.w**2

    state_shape = property(lambda self: (self.n, self.n))

    def start(self) -> np.ndarray:
        """The PSD start `J` (the eigenvector at `tau = 0`)."""
        return centering(self.n)

    def diag_term(self, S: np.ndarray) -> np.ndarray:
        """Shape `(n,)`: the diagonal of `sum_e c_e L_e S L_e'`."""
        i, j = self.dst, self.src
        v = self.ca2 * (S[i, i] - S[i, j] - S[j, i] + S[j, j])
        return np.bincount(i, weights=v, minlength=self.n)

    def apply(self, S: np.ndarray, tau: float) -> np.ndarray:
        """`T_tau(S) = J E[W S W'] J` for an `(n, n)` matrix `S`."""
        LS = self.Lq @ S
        SL = (self.Lq @ S.T).T
        X = S - tau * (LS + SL) + tau * tau * (self.Lq @ SL)
        X[np.diag_indices(self.n)] += tau * tau * self.diag_term(S)
        return _project(X)

    def dtau(self, S: np.ndarray, tau: float) -> np.ndarray:
        """`d T_tau(S) / d tau = J (-(Lq S + S Lq') + 2 tau (Lq S Lq' + D(S))) J`."""
        LS = self.Lq @ S
        SL = (self.Lq @ S.T).T
        X = -(LS + SL) + (2.0 * tau) * (self.Lq @ SL)
        X[np.diag_indices(self.n)] += (2.0 * tau) * self.diag_term(S)
        return _project(X)

    @property
    def threshold_method(self) -> str:
        """`method="auto"` of the threshold: `"circulant"` where the network is circulant
        (`circulant.py`: the Fourier reduction, from the graph, `q` and the weights), else
        `iid_forward.auto_method` (geneig, or newton on the forward operator for a large graph
        of small hop radius), from the graph only."""
        if self.circulant() is not None:
            return "circulant"
        return auto_method(self.n, self.src, self.dst)

    def circulant(self):
        """The Fourier-reduced operator (`circulant.CirculantIID`) where the network is
        circulant, else `None` (computed once)."""
        if not hasattr(self, "_circulant"):
            self._circulant = circulant_core(self)
        return self._circulant

    def newton_operator(self):
        """The operator the Newton root find runs on (`apply`, `adjoint`, `dtau`, `start`,
        `state_shape`, `to_full`): `IIDForward`, the same maps on symmetric states with two
        sparse products an application."""
        return IIDForward(self)

    def to_full(self, X, left: bool = False):
        return X

    def threshold_guess(self):
        """A first point for the Newton root find: `<J, A(J)> / <J, B(J)>`, the step at which
        the uniform second moment `J` keeps its size to first order (`T_tau = I - tau A +
        tau^2 B`); the root itself where `J` is the Perron vector (a directed cycle)."""
        return IIDForward(self).rayleigh_tau(self.start())

    def adjoint(self, R: np.ndarray, tau: float) -> np.ndarray:
        """`T_tau^*(R) = E[W' J R J W]` projected: `J E[W' R W] J` for `R = J R J`."""
        R = _project(R)
        LR = self.LqT @ R
        RL = (self.LqT @ R.T).T
        X = R - tau * (LR + RL) + tau * tau * (self.LqT @ RL)
        i, j = self.dst, self.src
        wgt = tau * tau * self.ca2 * R[i, i]
        np.add.at(X, (i, i), wgt)
        np.add.at(X, (j, j), wgt)
        np.add.at(X, (i, j), -wgt)
        np.add.at(X, (j, i), -wgt)
        return _project(X)

    def dense_lq(self) -> np.ndarray:
        return self.Lq.toarray()

    def edge_laplacians(self) -> np.ndarray:
        n, E = self.n, self.prm.num_edges
        Le = np.zeros((E, n, n))
        e = np.arange(E)
        Le[e, self.dst, self.dst] = self.prm.w
        Le[e, self.dst, self.src] = -self.prm.w
        return Le

    def expected_kron(self, tau: float) -> np.ndarray:
        """The `(n^2, n^2)` matrix `E[W⊗W]` in closed form (no enumeration).

        `E[W⊗W] = I⊗I - tau (Lq⊗I + I⊗Lq) + tau^2 (Lq⊗Lq + sum_e (q_e - q_e^2) L_e⊗L_e)`.
        """
        n = self.n
        Lq, I = self.dense_lq(), np.eye(n)
        out = np.kron(I, I) - tau * (np.kron(Lq, I) + np.kron(I, Lq)) + tau**2 * np.kron(Lq, Lq)
        for c, L in zip(self.c, self.edge_laplacians(), strict=False):
            out += tau**2 * c * np.kron(L, L)
        return out

    def dense(self, tau: float) -> np.ndarray:
        """`(J⊗J) E[W⊗W] (J⊗J)`: the matrix of `T_tau` on row-major `vec(S)`."""
        JJ = np.kron(centering(self.n), centering(self.n))
        return JJ @ self.expected_kron(tau) @ JJ

    def memory_bytes(self, copies: int) -> int:
        return 8 * self.n * self.n * copies

    @classmethod
    def check_size(cls, n: int, num_edges: int, copies: int, max_bytes, what: str) -> int:
        return check_iid_memory(n, num_edges, copies, max_bytes, what)

    @staticmethod
    def state_shape_of(n: int, edges) -> tuple:
        return (n, n)

    def initial_state(self, S0: np.ndarray, on_prob) -> np.ndarray:
        """The state at `k = 0` from `S0 = E[d(0) d(0)']` (the edge law does not enter)."""
        return S0

    def total(self, state: np.ndarray) -> np.ndarray:
        """`E[d d']` from the state."""
        return state

    @staticmethod
    def jax_apply(w, q, p, tau, X, *, n: int, src, dst):
        return iid_apply_jax(w, q, tau, X, n=n, src=src, dst=dst)


# ----------------------------------------------------------------------------- Markov core


class MarkovCore(HostCore):
    """Host-side Markov mode-conditioned maps, `Pi` applied edge by edge (or densely)."""

    kind = "markov"
    dense_max = 64
    threshold_method = "newton"
    has_geneig = False
    uses_p = True

    def __init__(self, prm: HostParams, pi: str = "edgewise"):
        if pi not in ("edgewise", "dense"):
            raise InputError(f"pi must be 'edgewise' or 'dense', got {pi!r}")
        self.prm = prm
        self.n, self.E = prm.n, prm.num_edges
        self.src, self.dst = prm.src, prm.dst
        self.pi = pi
        self._pi_dense = self.pi_matrix() if pi == "dense" else None

    @property
    def state_shape(self):
        return (2,) * self.E + (self.n, self.n)

    @property
    def num_modes(self) -> int:
        return 1 << self.E

    def transition_matrices(self) -> np.ndarray:
        p, q = self.prm.p, self.prm.q
        return np.stack([np.stack([1 - q, q], -1), np.stack([p, 1 - p], -1)], -2)  # (E,2,2)

    def pi_matrix(self) -> np.ndarray:
        """The dense `(M, M)` mode transition matrix (small `E` only)."""
        out = np.ones((1, 1))
        for P in self.transition_matrices():
            out = np.kron(out, P)
        return out

    def mode_probs(self, on_prob: np.ndarray) -> np.ndarray:
        """Shape `(2,)*E`: product law of the modes for per-edge on-probabilities."""
        out = np.ones(())
        for pe in np.asarray(on_prob, np.float64):
            out = np.multiply.outer(out, np.array([1.0 - pe, pe]))
        return out

    def stationary_on(self) -> np.ndarray:
        return self.prm.q / (self.prm.p + self.prm.q)

    def start_weights(self) -> np.ndarray:
        """The mode weights of the eigen-solves' start, shape `(2,) * |E|`: the stationary
        mode law mixed half and half with the uniform one. Every mode gets at least
        `1 / (2 M)`: where an edge's recovery probability is tiny the stationary law puts
        almost nothing on the modes with that edge on, and the eigenvector of the spectral
        radius can live there (the radius is then a crossing of two eigenvalues, the
        all-off modes' one at `1 - O(q)`); a start without it leaves Arnoldi on the
        smaller eigenvalue, converged to its tolerance."""
        pi = self.mode_probs(self.stationary_on())
        return 0.5 * (pi + 1.0 / pi.size)

    def start(self) -> np.ndarray:
        """PSD start: `w_s J` in every mode `s` (`start_weights`)."""
        return self.start_weights()[..., None, None] * centering(self.n)

    # --- pieces
    def _ax(self, e: int, v: int):
        return (slice(None),) * e + (v,)

    def _left_w(self, X: np.ndarray, tau: float) -> np.ndarray:
        """`W_s X_s` for every mode (rows)."""
        Y = X.copy()
        for e in range(self.E):
            i, j = self.dst[e], self.src[e]
            a = self.prm.w[e]
            on = self._ax(e, 1)
            Y[on][..., i, :] -= (tau * a) * (X[on][..., i, :] - X[on][..., j, :])
        return Y

    def _right_wt(self, X: np.ndarray, tau: float) -> np.ndarray:
        """`X_s W_s'` for every mode (columns)."""
        Y = X.copy()
        for e in range(self.E):
            i, j = self.dst[e], self.src[e]
            a = self.prm.w[e]
            on = self._ax(e, 1)
            Y[on][..., :, i] -= (tau * a) * (X[on][..., :, i] - X[on][..., :, j])
        return Y

    def _left_wt(self, X: np.ndarray, tau: float) -> np.ndarray:
        """`W_s' X_s` for every mode: row i loses tau a X_i, row j gains it."""
        Y = X.copy()
        for e in range(self.E):
            i, j = self.dst[e], self.src[e]
            a = self.prm.w[e]
            on = self._ax(e, 1)
            d = (tau * a) * X[on][..., i, :]
            Y[on][..., i, :] -= d
            Y[on][..., j, :] += d
        return Y

    def _right_w(self, X: np.ndarray, tau: float) -> np.ndarray:
        """`X_s W_s` for every mode (columns)."""
        Y = X.copy()
        for e in range(self.E):
            i, j = self.dst[e], self.src[e]
            a = self.prm.w[e]
            on = self._ax(e, 1)
            d = (tau * a) * X[on][..., :, i]
            Y[on][..., :, i] -= d
            Y[on][..., :, j] += d
        return Y

    def _mix(self, X: np.ndarray, transpose: bool) -> np.ndarray:
        """In place. `transpose=True`: `Y_{s'} = sum_s Pi[s, s'] X_s`;
        else `Y_s = sum_{s'} Pi[s, s'] X_{s'}`.

        Per edge (rows of `P_e` sum to 1): forward `d = q x0 - p x1`, `x0 -= d`, `x1 += d`;
        backward `d = x1 - x0`, `x0 += q d`, `x1 -= p d`. Two half-size buffers, reused.
        """
        if self.pi == "dense":
            flat = X.reshape(self.num_modes, -1)
            P = self._pi_dense.T if transpose else self._pi_dense
            return (P @ flat).reshape(X.shape)
        p, q = self.prm.p, self.prm.q
        half = X[self._ax(0, 0)].shape
        d, t = np.empty(half), np.empty(half)
        for e in range(self.E):
            x0, x1 = X[self._ax(e, 0)], X[self._ax(e, 1)]
            d.shape = t.shape = x0.shape  # same number of elements for every edge
            if transpose:
                np.multiply(x0, q[e], out=d)
                np.multiply(x1, p[e], out=t)
                d -= t
                x0 -= d
                x1 += d
            else:
                np.subtract(x1, x0, out=d)
                np.multiply(d, q[e], out=t)
                x0 += t
                np.multiply(d, p[e], out=t)
                x1 -= t
        return X

    def apply(self, X: np.ndarray, tau: float) -> np.ndarray:
        """`T(Q)_{s'} = sum_s Pi[s, s'] J W_s Q_s W_s' J` on shape `(2,)*E + (n, n)`."""
        Y = _project(self._right_wt(self._left_w(X, tau), tau), inplace=True)
        return self._mix(Y, transpose=True)

    def adjoint(self, R: np.ndarray, tau: float) -> np.ndarray:
        """`T^*(R)_s = J W_s' J (sum_{s'} Pi[s, s'] R_{s'}) J W_s J`."""
        Y = _project(R)
        Y = _project(self._mix(Y, transpose=False), inplace=True)
        return _project(self._right_w(self._left_wt(Y, tau), tau), inplace=True)

    #: from this state size (`2^|E| N^2` numbers) on, the Newton root find runs on the compiled
    #: operator (`compiled.CompiledMarkov`); below it, on this host core (no compilation).
    compiled_min = 1 << 16

    def newton_operator(self):
        """The operator of the Newton root find: the compiled float64 one
        (`compiled.CompiledMarkov`) from `compiled_min` numbers on, else this core."""
        if markov_state_numbers(self.E, self.n) < self.compiled_min:
            return self
        return CompiledMarkov(self)

    def to_full(self, X, left: bool = False):
        """The state itself (the host core works on the full state; `left` as for
        `compiled.CompiledMarkov.to_full`)."""
        return X

    def dtau(self, X: np.ndarray, tau: float) -> np.ndarray:
        """`d T_tau(Q) / d tau`: `sum_s Pi[s, s'] J (-(L_s Q_s W_s' + W_s Q_s L_s')) J`, from
        `W Q + Q W' - 2 W Q W' = tau (L Q + Q L') - 2 tau^2 L Q L'` (divided by `-tau`)."""
        A = self._left_w(X, tau)
        B = self._right_wt(X, tau)
        C = self._right_wt(A, tau)
        Y = (A + B - 2.0 * C) / (-tau)
        return self._mix(_project(Y, inplace=True), transpose=True)

    def threshold_guess(self):
        """The i.i.d. threshold with every edge on w.p. its stationary on-probability: a first
        point for the Newton root find (exact where `p + q = 1`), or `None` where the i.i.d.
        solve fails."""
        iid = IIDCore(
            params_from_arrays(IIDCore, self.n, self.prm.edges, self.prm.w, self.stationary_on())
        )
        ge = GenEigIID(iid)
        try:
            r = solve_radius(ge.apply, ge.state_shape, ge.start(), method="arnoldi", tol=1e-8)
        except Exception:  # noqa: BLE001 - only a starting point: the root find is safeguarded
            return None
        return 1.0 / r.rho if r.converged and np.isfinite(r.rho) and r.rho > 0 else None

    #: `guess_slope` forms the i.i.d. matrix up to this many nodes (`n^2 x n^2`, dense).
    guess_slope_max_n = 32

    def guess_slope(self, tau: float):
        """`d rho / d tau` at `tau` of the i.i.d. model of `threshold_guess` (dense, central
        differences; `None` above `guess_slope_max_n` nodes): a first slope for the Newton
        root find in place of the left Perron vector of this operator. The root find does
        not rely on it: its later steps are secant steps, each value is an eigen-solve of
        this operator, and the final bracket is checked."""
        if self.n > self.guess_slope_max_n:
            return None
        iid = IIDCore(
            params_from_arrays(IIDCore, self.n, self.prm.edges, self.prm.w, self.stationary_on())
        )
        VV = np.kron(*(2 * (orthonormal_complement_of_ones(self.n),)))

        def rho(t):  # on (1-perp)⊗(1-perp): the projection's zero eigenvalues left out
            return np.abs(np.linalg.eigvals(VV.T @ iid.expected_kron(t) @ VV)).max()

        h = 1e-4 * tau
        rp, rm = rho(tau + h), rho(tau - h)
        d = float((rp - rm) / (2.0 * h))
        return d if np.isfinite(d) and d > 0.0 else None

    def mode_w(self, tau: float) -> np.ndarray:
        """Shape `(M, n, n)`: `W_s = I - tau L_s` for every mode (small `E` only)."""
        M, n = self.num_modes, self.n
        modes = ((np.arange(M)[:, None] >> (self.E - 1 - np.arange(self.E))) & 1).astype(float)
        Le = IIDCore(
            params_from_arrays(IIDCore, n, self.prm.edges, self.prm.w, self.prm.q)
        ).edge_laplacians()
        return np.eye(n) - tau * np.einsum("me,eab->mab", modes, Le)

    def dense(self, tau: float) -> np.ndarray:
        """The `(M n^2, M n^2)` matrix of the operator (`Pi` formed; tiny problems only)."""
        J = centering(self.n)
        JJ = np.kron(J, J)
        G = np.stack([JJ @ np.kron(W, W) for W in self.mode_w(tau)])  # (M, n2, n2)
        K = np.einsum("st,sab->tasb", self.pi_matrix(), G)
        d = self.num_modes * self.n * self.n
        return K.reshape(d, d)

    def memory_bytes(self, copies: int) -> int:
        return 8 * markov_state_numbers(self.E, self.n) * copies

    @classmethod
    def check_size(cls, n: int, num_edges: int, copies: int, max_bytes, what: str) -> int:
        return check_markov_memory(num_edges, n, copies, max_bytes, what)

    @staticmethod
    def state_shape_of(n: int, edges) -> tuple:
        return (2,) * len(edges) + (n, n)

    def initial_state(self, S0: np.ndarray, on_prob) -> np.ndarray:
        """`Q_s(0) = P(sigma(0) = s) S0` for the model's initial edge law."""
        return self.mode_probs(np.asarray(on_prob, np.float64))[..., None, None] * S0

    def total(self, state: np.ndarray) -> np.ndarray:
        """`E[d d'] = sum_s Q_s`."""
        return state.reshape((-1, self.n, self.n)).sum(axis=0)

    @staticmethod
    def jax_apply(w, q, p, tau, X, *, n: int, src, dst):
        return markov_apply_jax(w, p, q, tau, X, n=n, src=src, dst=dst)


def make_core(prm: HostParams, pi: str = "edgewise") -> HostCore:
    """The model's host core for concrete parameters (`prm.core` is the class)."""
    return prm.core(prm, pi=pi)


def model_core(model, what: str = "the mean-square analysis", pi: str = "edgewise") -> HostCore:
    """`make_core(host_params(model, what), pi)`."""
    return make_core(host_params(model, what), pi=pi)


class SecondMomentOperator:
    """The mean-square operator `T_tau` of a model at a fixed `tau` (host side, float64).

    For the i.i.d. model the state is an `(n, n)` matrix `S` and
    `apply(S) = J E[W S W'] J`; for the Markov model it is an array of shape `(2,)*E + (n, n)`
    (the mode-conditioned second moments `Q_s`) and
    `apply(Q)_{s'} = sum_s Pi[s,s'] J W_s Q_s W_s' J`.
    `rho(T_tau) < 1` iff mean-square consensus (Propositions 1 and 2 of the paper).

    **Methods:** `apply`, `adjoint` (the Hilbert–Schmidt adjoint), `start()` (a PSD start),
    `dense()` (the full matrix: `(J⊗J) E[W⊗W] (J⊗J)`, or `Gamma Theta` up to similarity,
    small problems only), `expected_kron()` (i.i.d.: `E[W⊗W]` in closed form),
    `as_linear_operator()` (a `scipy.sparse.linalg.LinearOperator` on flattened states).
    """

    def __init__(self, core, tau: float):
        self.core = core
        self.tau = float(tau)

    state_shape = property(lambda self: self.core.state_shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.state_shape))

    def apply(self, X):
        return self.core.apply(np.asarray(X, np.float64).reshape(self.state_shape), self.tau)

    def adjoint(self, X):
        return self.core.adjoint(np.asarray(X, np.float64).reshape(self.state_shape), self.tau)

    def start(self):
        return self.core.start()

    def dense(self):
        return self.core.dense(self.tau)

    def expected_kron(self):
        if not hasattr(self.core, "expected_kron"):
            raise InputError("expected_kron is the i.i.d. E[W⊗W]; the Markov operator has dense()")
        return self.core.expected_kron(self.tau)

    def as_linear_operator(self, adjoint: bool = False):
        from scipy.sparse.linalg import LinearOperator

        f = self.adjoint if adjoint else self.apply
        return LinearOperator(
            (self.size, self.size), matvec=lambda v: f(v).ravel(), dtype=np.float64
        )


def second_moment_operator(model, tau: float, *, pi: str = "edgewise") -> SecondMomentOperator:
    """The mean-square operator `T_tau` of `model`, host side in float64.

    See docs/theory/mean-square.md.

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` (concrete parameters).
    - `tau`: the step size `tau > 0` (for the `exp` variant pass `1 - exp(-tau)`).
    - `pi`: Markov only: `"edgewise"` (default; `Pi` never formed) or `"dense"` (a baseline).

    **Returns:** a `SecondMomentOperator`.

    >>> import jaxcons as jc
    >>> op = jc.second_moment_operator(jc.IIDModel(jc.paper4(), 0.5), 1.0)
    >>> op.state_shape, op.dense().shape
    ((4, 4), (16, 16))
    """

    check_range("tau", tau, lo=0.0)
    return SecondMomentOperator(make_core(host_params(model), pi=pi), tau)


#: The host-side operator core of each model type (`analysis_core`); a new model type with a
#: second-moment operator registers its core here (`register_analysis_core`).
ANALYSIS_CORES: dict[type, type] = {IIDModel: IIDCore, MarkovModel: MarkovCore}


def register_analysis_core(model_type: type, core: type) -> None:
    """Make `core` (a `HostCore` subclass) the mean-square operator of `model_type`."""
    if not (isinstance(core, type) and issubclass(core, HostCore)):
        raise InputError(f"core must be a HostCore subclass, got {core!r}")
    ANALYSIS_CORES[model_type] = core


def analysis_core(model) -> type:
    """The `HostCore` class of `model`'s second-moment operator (the registry entry of its type
    or of the nearest registered base class); `ModelError` for a model without one."""
    for t in type(model).__mro__:
        if t in ANALYSIS_CORES:
            return ANALYSIS_CORES[t]
    raise ModelError(
        f"{type(model).__name__} has no mean-square analysis (no second-moment operator)"
    )
