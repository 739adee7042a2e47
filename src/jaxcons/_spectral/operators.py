"""The second-moment operators (docs/theory/mean-square.md), host side and JAX side.

Host side (NumPy/SciPy, always float64, whatever `jax_enable_x64` says) for the heavy linear
algebra; JAX side (`iid_apply_jax`, `markov_apply_jax`) only for the derivative rules, where the
operator is applied once to a fixed eigenvector with the parameters traced.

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

import os
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.linalg import blas, lapack

from .._errors import InputError, ModelError
from .._network import AbstractNetworkModel, IIDModel, MarkovModel
from .._validate import check_range, concrete
from .basis import _ones_reflector, orthonormal_complement_of_ones  # noqa: F401
from .compiled import CompiledMarkov
from .eigensolve import DENSE_MAX, solve_radius
from .errors import ProblemTooLargeError
from .iid_forward import IIDForward, auto_method

# ------------------------------------------------------------------------------------ params


@dataclass(frozen=True)
class HostParams:
    """Concrete float64 parameters of a model: what the host-side solvers need.

    `core` is the model's host-side core class (`IIDCore`, `MarkovCore`, ...), looked up by the
    model's type in `ANALYSIS_CORES` (`analysis_core`); past that lookup the analysis never asks
    for the model's type.
    """

    core: type
    n: int
    edges: tuple
    w: np.ndarray  # (E,) weights a_e
    q: np.ndarray  # (E,) on-probability (iid) / recovery probability (markov)
    p: np.ndarray | None  # (E,) failure probability (markov), None where the model has none

    @property
    def num_edges(self) -> int:
        return len(self.edges)

    @property
    def src(self) -> np.ndarray:
        return np.array([e[0] for e in self.edges], dtype=np.int64)

    @property
    def dst(self) -> np.ndarray:
        return np.array([e[1] for e in self.edges], dtype=np.int64)


def _analysis_model(model):
    if not isinstance(model, AbstractNetworkModel):
        raise ModelError(
            f"model must be a jaxcons IIDModel or MarkovModel, got {type(model).__name__}"
        )
    return model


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


def params_from_arrays(core, n, edges, w, q, p=None) -> HostParams:
    return HostParams(
        core,
        int(n),
        tuple(edges),
        np.asarray(w, np.float64).reshape(-1).copy(),
        np.asarray(q, np.float64).reshape(-1).copy(),
        None if p is None else np.asarray(p, np.float64).reshape(-1).copy(),
    )


def weight_rescaled(prm):
    """`(prm', e)`: the parameters with every weight divided by `2^e`, the power of two nearest
    below the largest weight (`e = 0`: unchanged). `T_tau` with weights `a` is `T_{tau 2^e}`
    with weights `a / 2^e`, so `rho` and the threshold map exactly (powers of two)."""
    import dataclasses

    w = prm.w
    top = float(np.max(w)) if w.size else 1.0
    if not (np.isfinite(top) and top > 0.0):
        return prm, 0
    e = int(np.floor(np.log2(top)))
    if e == 0:
        return prm, 0
    return dataclasses.replace(prm, w=np.ldexp(w, -e)), e


def centering(n: int) -> np.ndarray:
    """The `(n, n)` projector `J = I - 11'/n`."""
    return np.eye(n) - np.full((n, n), 1.0 / n)


def _project(x: np.ndarray, inplace: bool = False) -> np.ndarray:
    """`J X J` on the last two axes (a new array unless `inplace`)."""
    if not inplace:
        x = x.copy()
    x -= x.mean(axis=-1, keepdims=True)
    x -= x.mean(axis=-2, keepdims=True)
    return x


# -------------------------------------------------------------------------------- memory


def available_bytes() -> int:
    """Free physical memory (MemAvailable), or 4 GiB when it cannot be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - non-Linux
        pass
    try:  # pragma: no cover
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover
        return 4 << 30


def _gib(b: float) -> str:
    return f"{b / 2**30:.3g} GiB"


def markov_state_numbers(num_edges: int, n: int) -> int:
    """`2^|E| N^2`: the size of the Markov mode-conditioned second moment."""
    return (1 << num_edges) * n * n


def _limit(max_bytes: int | None) -> tuple[int, str]:
    """The byte limit of a size check and how to name it in a message. The default (80% of the
    free memory) can only refuse a problem, never change which method runs."""
    if max_bytes is None:
        return int(0.8 * available_bytes()), "80% of this machine's free memory"
    return int(max_bytes), f"max_bytes={int(max_bytes)}"


def check_markov_memory(num_edges: int, n: int, copies: int, max_bytes: int | None, what: str):
    """Raise `ProblemTooLargeError` (before any work) if `copies` Markov states do not fit.

    The rule: a solve holds `copies` float64 states of `2^|E| N^2` numbers, so it needs
    `8 * copies * 2^|E| * N^2` bytes; each further edge doubles it.
    """
    numbers = markov_state_numbers(num_edges, n)
    need = 8 * numbers * copies
    limit, name = _limit(max_bytes)
    if need > limit:
        raise ProblemTooLargeError(
            f"{what}: the Markov state has 2^|E| N^2 = 2^{num_edges} * {n}^2 = {numbers:.4g} "
            f"numbers ({_gib(8 * numbers)} in float64) and the solve holds {copies} of them: "
            f"it needs 8 * {copies} * 2^{num_edges} * {n}^2 bytes = {_gib(need)}, more than the "
            f"{_gib(limit)} allowed ({name}). Each edge doubles the need: use a graph with "
            "fewer edges, or raise max_bytes on a machine with that much memory."
        )
    return need


def check_iid_memory(n: int, num_edges: int, copies: int, max_bytes: int | None, what: str):
    """Raise `ProblemTooLargeError` (before any work) if `copies` `N x N` states do not fit.

    The rule: a solve holds `copies` float64 `N x N` matrices, `8 * copies * N^2` bytes (the
    threshold's Schur factorisation and each Lyapunov solve also cost `O(N^3)` operations).
    """
    numbers = n * n
    need = 8 * numbers * copies
    limit, name = _limit(max_bytes)
    if need > limit:
        raise ProblemTooLargeError(
            f"{what}: the i.i.d. second-moment state is an N x N matrix, N^2 = {n}^2 = "
            f"{numbers:.4g} numbers ({_gib(8 * numbers)} in float64), and the solve holds "
            f"{copies} of them: it needs 8 * {copies} * {n}^2 bytes = {_gib(need)}, more than "
            f"the {_gib(limit)} allowed ({name}). The need grows as N^2 (the work as N^3): use "
            "a graph with fewer nodes, or raise max_bytes on a machine with that much memory."
        )
    return need


# ----------------------------------------------------------------------------- host cores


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
        """`method="auto"` of the threshold: `iid_forward.auto_method` (geneig, or newton on
        the forward operator for a large graph of small hop radius), from the graph only."""
        return auto_method(self.n, self.src, self.dst)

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

    def start(self) -> np.ndarray:
        """PSD start: `pi_s J` in every mode `s` (stationary mode law)."""
        return self.mode_probs(self.stationary_on())[..., None, None] * centering(self.n)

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


# ------------------------------------------------------ i.i.d. generalized-eigenvalue form


def _split(A: np.ndarray, m: int) -> int:
    k = m // 2
    if 0 < k < m and A[k, k - 1] != 0.0:  # do not split a 2x2 block of the real Schur form
        k += 1
    return k


def _sylvester_inplace(A: np.ndarray, B: np.ndarray, X: np.ndarray, block: int) -> None:
    """Overwrite `X` (a view) with the solution `Y` of `A Y + Y B' = X`."""
    m, n = X.shape
    if m <= block and n <= block:
        Y, scale, info = lapack.dtrsyl(A, B, X, trana="N", tranb="T", isgn=1)
        if info < 0:
            raise FloatingPointError(f"dtrsyl failed (info={info})")
        X[...] = Y / scale if scale != 1.0 else Y
        return
    if m >= n:
        k = _split(A, m)
        _sylvester_inplace(A[k:, k:], B, X[k:], block)
        A12 = A[:k, k:]
        if A12.any():  # zero for a block-diagonal A: no product
            X[:k] -= A12 @ X[k:]
        _sylvester_inplace(A[:k, :k], B, X[:k], block)
    else:
        k = _split(B, n)
        _sylvester_inplace(A, B[k:, k:], X[:, k:], block)
        B12 = B[:k, k:]
        if B12.any():
            X[:, :k] -= X[:, k:] @ B12.T
        _sylvester_inplace(A, B[:k, :k], X[:, :k], block)


def _lyapunov_inplace(T: np.ndarray, X: np.ndarray, block: int) -> None:
    """Overwrite the symmetric `X` (a view, both triangles) with the symmetric solution of
    `T Y + Y T' = X`: the recursion on the lower-right block, the off-diagonal block (a
    Sylvester solve) and the upper-left block halves the work of the general solver."""
    n = X.shape[0]
    if n <= block:
        _sylvester_inplace(T, T, X, block)
        X[...] = 0.5 * (X + X.T)  # symmetric to rounding: exactly
        return
    k = _split(T, n)
    T12 = T[:k, k:]
    _lyapunov_inplace(T[k:, k:], X[k:, k:], block)
    X12 = X[:k, k:]
    if T12.any():
        X12 -= T12 @ X[k:, k:]
    _sylvester_inplace(T[:k, :k], T[k:, k:], X12, block)
    if T12.any():
        W = T12 @ X12.T
        X[:k, :k] -= W + W.T
    _lyapunov_inplace(T[:k, :k], X[:k, :k], block)
    X[k:, :k] = X12.T


def solve_lyapunov_triangular(T: np.ndarray, C: np.ndarray, block: int = 64) -> np.ndarray:
    """Solve `T X + X T' = C` for upper quasi-triangular `T` and symmetric `C` (its symmetric
    part is used); the solution is symmetric. About half the work of
    `solve_sylvester_triangular(T, T, C)`."""
    X = 0.5 * (np.asarray(C, np.float64) + np.asarray(C, np.float64).T)
    _lyapunov_inplace(np.asarray(T, np.float64), X, int(block))
    return X


def solve_sylvester_triangular(A: np.ndarray, B: np.ndarray, C: np.ndarray, block: int = 64):
    """Solve `A X + X B' = C` for upper quasi-triangular `A` (m, m) and `B` (n, n).

    Recursive blocking (Jonsson–Kågström), solved in place in one output array: the updates
    are matrix products (BLAS 3), skipped where the off-diagonal block is zero, the leaves
    LAPACK `dtrsyl`.
    """
    X = np.array(C, dtype=np.float64, copy=True)
    _sylvester_inplace(np.asarray(A, np.float64), np.asarray(B, np.float64), X, int(block))
    return X


def _diagonal_blocks(T: np.ndarray) -> np.ndarray:
    """Shape `(n,)`: for each index of a quasi-triangular `T`, the size (1 or 2) of its
    diagonal block (a 2x2 block where the subdiagonal entry is nonzero)."""
    n = T.shape[0]
    sub = np.diag(T, -1) != 0.0
    size = np.ones(n, np.int64)
    k = 0
    while k < n:
        if k + 1 < n and sub[k]:
            size[k] = size[k + 1] = 2
            k += 2
        else:
            k += 1
    return size


#: A real Schur form whose part off its diagonal blocks is below this times `n eps ||T||_F`
#: is block diagonal to within the backward error of the factorisation itself (the matrix is
#: normal: a directed cycle, any symmetric `Lq`); it is then solved block by block.
BLOCK_DIAGONAL_RTOL = 8.0


class _BlockDiagonal:
    """Products with and Lyapunov solves `T X + X T' = C` for a block-diagonal `T` ordered
    with its `n1` 1x1 blocks `t1` first, then its `nb` 2x2 blocks `T2` (shape `(nb, 2, 2)`).

    Every pair of blocks is an independent system of at most 4 unknowns; their inverses are
    formed once, so a solve is `O(n^2)`.
    """

    def __init__(self, t1: np.ndarray, T2: np.ndarray):
        self.t1, self.T2 = t1, T2
        self.n1, self.nb = len(t1), len(T2)
        I2 = np.eye(2)
        self.W11 = 1.0 / (t1[:, None] + t1[None, :])
        # row block i (1x1), column block J: y (t_i I + T_J') = c
        self.G12 = np.linalg.inv(t1[:, None, None, None] * I2 + T2.transpose(0, 2, 1)[None])
        # row block I, column block j (1x1): (T_I + t_j I) y = c
        self.G21 = np.linalg.inv(T2[:, None] + t1[None, :, None, None] * I2)
        # 2x2 by 2x2: kron(T_I, I) + kron(I, T_J) on the row-major vec of the block
        K = np.einsum("iac,bd->iabcd", T2, I2)[:, None] + np.einsum("ac,jbd->jabcd", I2, T2)[None]
        self.G22 = np.linalg.inv(K.reshape(self.nb, self.nb, 4, 4))

    def left(self, Y: np.ndarray) -> np.ndarray:
        """`T @ Y`."""
        out = np.empty_like(Y)
        n1 = self.n1
        out[:n1] = self.t1[:, None] * Y[:n1]
        if self.nb:
            Y2 = Y[n1:].reshape(self.nb, 2, -1)
            out[n1:] = np.einsum("kab,kbj->kaj", self.T2, Y2).reshape(2 * self.nb, -1)
        return out

    def sandwich(self, Y: np.ndarray) -> np.ndarray:
        """`T Y T'`."""
        return self.left(self.left(Y).T).T

    def solve(self, C: np.ndarray) -> np.ndarray:
        n1, nb = self.n1, self.nb
        X = np.empty_like(C)
        X[:n1, :n1] = C[:n1, :n1] * self.W11
        if nb:
            c12 = C[:n1, n1:].reshape(n1, nb, 2)
            X[:n1, n1:] = np.einsum("ijb,ijba->ija", c12, self.G12).reshape(n1, 2 * nb)
            c21 = C[n1:, :n1].reshape(nb, 2, n1).transpose(0, 2, 1)
            x21 = np.einsum("ijab,ijb->ija", self.G21, c21)
            X[n1:, :n1] = x21.transpose(0, 2, 1).reshape(2 * nb, n1)
            c22 = C[n1:, n1:].reshape(nb, 2, nb, 2).transpose(0, 2, 1, 3).reshape(nb, nb, 4)
            x22 = np.einsum("ijab,ijb->ija", self.G22, c22).reshape(nb, nb, 2, 2)
            X[n1:, n1:] = x22.transpose(0, 2, 1, 3).reshape(2 * nb, 2 * nb)
        return X

    def transposed(self) -> _BlockDiagonal:
        """The same for `T'`: every small system is transposed, so are the inverses (views)."""
        out = object.__new__(_BlockDiagonal)
        out.t1, out.T2 = self.t1, self.T2.transpose(0, 2, 1)
        out.n1, out.nb, out.W11 = self.n1, self.nb, self.W11
        out.G12 = self.G12.transpose(0, 1, 3, 2)
        out.G21 = self.G21.transpose(0, 1, 3, 2)
        out.G22 = self.G22.transpose(0, 1, 3, 2)
        return out


def _block_diagonal_form(T: np.ndarray, Z: np.ndarray):
    """`(T, Z, blocks)` reordered (1x1 blocks first) with `T` exactly block diagonal, where
    the real Schur form `T` is block diagonal to within rounding; else `None`."""
    n = T.shape[0]
    size = _diagonal_blocks(T)
    first = np.flatnonzero(size == 2)[::2]  # the first index of each 2x2 block
    big = float(np.max(np.abs(T))) if T.size else 0.0
    if not big > 0.0:
        return None
    off = np.triu(T, 1) / big  # scaled: entries near the underflow threshold do not square to 0
    off[first, first + 1] = 0.0  # inside the 2x2 blocks
    if not np.linalg.norm(off) <= BLOCK_DIAGONAL_RTOL * n * np.finfo(float).eps * np.linalg.norm(
        T / big
    ):
        return None
    ones = np.flatnonzero(size == 1)
    order = np.concatenate([ones, np.stack([first, first + 1], -1).reshape(-1)]).astype(np.int64)
    t1 = T[ones, ones].copy()
    T2 = (
        np.stack(
            [
                np.stack([T[first, first], T[first, first + 1]], -1),
                np.stack([T[first + 1, first], T[first + 1, first + 1]], -1),
            ],
            -2,
        )
        if len(first)
        else np.zeros((0, 2, 2))
    )
    Tb = np.zeros_like(T)
    n1 = len(ones)
    Tb[np.arange(n1), np.arange(n1)] = t1
    for a in range(2):
        for b in range(2):
            Tb[n1 + a + 2 * np.arange(len(first)), n1 + b + 2 * np.arange(len(first))] = T2[:, a, b]
    return Tb, Z[:, order], _BlockDiagonal(t1, T2)


#: numbers per chunk of gathered rows in the edge sums of `GenEigIID.b` (bounds their memory)
_EDGE_CHUNK_NUMBERS = 1 << 22
#: the edge sums gather four rows of `n - 1` numbers per edge, or form `S = P U'` (`2 n^3`
#: flops, at BLAS-3 speed): the product once `|E|` exceeds `n^2` over this
_EDGE_GATHER_PER_PRODUCT = 200


class GenEigIID:
    """`A^{-1} B` and its adjoint on symmetric `S = J S J`, in real-Schur coordinates.

    With `V` an orthonormal basis of `1-perp`, `M = V' Lq V = Z T Z'` (one real Schur
    factorisation) and `U = V Z`, a matrix `S = U Y U'` maps to `Y`; then
    `A(Y) = T Y + Y T'` (solved by `solve_sylvester_triangular`) and
    `B(Y) = T Y T' + U' D(U Y U') U`. The adjoint uses `T'` (reversed to upper form) and
    `B^*(Y) = T' Y T + sum_e c_e a_e^2 R_ii r_e r_e'`, `r_e = U_i - U_j`.
    `tau_dagger = 1 / rho(A^{-1} B)` (see docs/theory/mean-square.md).

    A symmetric `Lq` is diagonalised (`eigh`: `T` diagonal); a Schur form that is block
    diagonal to rounding (a normal `M`, e.g. a directed cycle) is made exactly block diagonal
    (`BLOCK_DIAGONAL_RTOL`). Then `A` is solved and `T Y T'` formed block by block in
    `O(n^2)`, and an application costs two `O(n^3)` products (`U Y` and `U' D U`).

    Scaling: `A` is of order `q` and `B` of order `q^2 + q (1 - q)`, so for small `q` the
    products in `B` underflow and the Lyapunov solves lose their accuracy long before `A^{-1} B`
    (of order 1: `tau_dagger` has a finite limit as `q -> 0`) does. Everything is therefore held
    divided by `s`, the power of two nearest below `max_e q_e a_e` (an exact rescaling):
    `A^{-1} B = (A/s)^{-1} (B/s)` with `B/s = s (T/s) Y (T/s)' + U' (D/s)(U Y U') U`.
    """

    def __init__(self, core: IIDCore):
        self.core = core
        n = core.n
        u, beta = _ones_reflector(n)
        # M = V' Lq V = (H Lq H)[1:, 1:] in O(n^2) from the reflection
        L = core.Lq.toarray()
        HL = L - beta * np.outer(u, u @ L)
        M = (HL - beta * np.outer(HL @ u, u))[1:, 1:]
        qa = core.prm.q * core.prm.w
        top = float(np.max(qa)) if qa.size else 1.0
        self.s = float(np.ldexp(1.0, int(np.floor(np.log2(top))))) if top > 0 else 1.0
        self._bd = None
        if (core.Lq != core.LqT).nnz == 0:  # symmetric: T diagonal
            lam, Z = sla.eigh(0.5 * (M + M.T), driver="evd")
            T = np.diag(lam)
            self._bd = _BlockDiagonal(lam / self.s, np.zeros((0, 2, 2)))
        else:
            T, Z = sla.schur(M, output="real")
            form = _block_diagonal_form(T, Z)
            if form is not None:
                T, Z, bd = form
                self._bd = _BlockDiagonal(bd.t1 / self.s, bd.T2 / self.s)
        T = T / self.s
        self._bdt = self._bd.transposed() if self._bd is not None else None
        self.ca2 = core.ca2 / self.s
        self.T = T
        # U = V Z = H [0; Z], again from the reflection
        self.U = np.vstack([np.zeros((1, n - 1)), Z])
        self.U -= beta * np.outer(u, u[1:] @ Z)
        self.Tt_rev = T.T[::-1, ::-1].copy()  # upper quasi-triangular form of T'
        self._Tu_c = np.triu(T)  # the upper triangle, C and Fortran ordered, and the
        self._Tu_f = np.asfortranarray(self._Tu_c)  # 2x2 blocks' subdiagonal (k+1, k)
        k = np.flatnonzero(np.diag(T, -1) != 0.0)
        self._sub = (k, T[k + 1, k].copy())
        self.n1 = n - 1
        self.block_diagonal = self._bd is not None

    state_shape = property(lambda self: (self.n1, self.n1))

    def start(self):
        return np.eye(self.n1)

    def to_full(self, Y):
        return self.U @ Y @ self.U.T

    def from_full(self, S):
        return self.U.T @ S @ self.U

    def _edge_sums(self, P: np.ndarray) -> np.ndarray:
        """Shape `(n,)`: `d_i = sum_{e = (j, i)} c_e a_e^2 / s (S_ii - S_ij - S_ji + S_jj)` for
        `S = P U'`, i.e. `(P_i - P_j) . (U_i - U_j)`, in chunks of edges."""
        c = self.core
        i, j = c.dst, c.src
        if len(i) * _EDGE_GATHER_PER_PRODUCT > self.n1 * self.n1:
            # many edges: one product S = P U' and the four entries per edge from it
            S = P @ self.U.T
            v = S[i, i] - S[i, j] - S[j, i] + S[j, j]
            return np.bincount(i, weights=self.ca2 * v, minlength=c.n)
        v = np.empty(len(i))
        step = max(1, _EDGE_CHUNK_NUMBERS // max(1, self.n1))
        for a in range(0, len(i), step):
            ii, jj = i[a : a + step], j[a : a + step]
            v[a : a + step] = np.einsum("ij,ij->i", P[ii] - P[jj], self.U[ii] - self.U[jj])
        return np.bincount(i, weights=self.ca2 * v, minlength=c.n)

    def _gram(self, d: np.ndarray) -> np.ndarray:
        """`U' diag(d) U` (symmetric: two rank-k updates, the rows with `d > 0` and `d < 0`)."""
        out = None
        for mask, sign in ((d > 0, 1.0), (d < 0, -1.0)):
            if not mask.any():
                continue
            a = self.U[mask] * np.sqrt(np.abs(d[mask]))[:, None]
            if out is None:
                out = blas.dsyrk(sign, a.T, trans=0)
            else:
                out = blas.dsyrk(sign, a.T, beta=1.0, c=out, trans=0, overwrite_c=1)
        if out is None:
            return np.zeros((self.n1, self.n1))
        out = np.triu(out)
        out += np.triu(out, 1).T
        return out

    def _tri_left(self, Y, transpose: bool = False):
        """`T @ Y` (or `T' @ Y`) for the quasi-triangular `T`: a triangular product (BLAS
        `trmm`, half the work of a general one) on the transposed Fortran views, plus the
        subdiagonal entries of the 2x2 blocks."""
        k, sub = self._sub
        if transpose:  # (T' Y)' = Y' T: times the upper triangle
            out = blas.dtrmm(1.0, self._Tu_f, Y.T, side=1, lower=0).T
            out[k] += sub[:, None] * Y[k + 1]
        else:  # (T Y)' = Y' T': times the lower triangle T' (the C-ordered T read as Fortran)
            out = blas.dtrmm(1.0, self._Tu_c.T, Y.T, side=1, lower=1).T
            out[k + 1] += sub[:, None] * Y[k]
        return out

    def _sandwich(self, Y, transpose: bool = False):
        """`T Y T'` (or `T' Y T`)."""
        if self._bd is not None:
            return (self._bdt if transpose else self._bd).sandwich(Y)
        Y = np.asarray(Y, np.float64)
        return self._tri_left(self._tri_left(Y, transpose).T, transpose).T

    def b(self, Y):
        """`B(Y) / s` in these coordinates."""
        d = self._edge_sums(self.U @ Y)
        out = self._gram(d)
        out += self.s * self._sandwich(Y)
        return out

    def solve_a(self, C):
        """The solution `X` of `T X + X T' = C` (`A^{-1}(C)` in these scaled coordinates)."""
        if self._bd is not None:
            return self._bd.solve(C)
        return solve_lyapunov_triangular(self.T, C)

    def apply(self, Y, tau=None):
        """`A^{-1} B (Y)`."""
        return self.solve_a(self.b(Y))

    def adjoint(self, Y, tau=None):
        """`A^{-*} B^* (Y)`: its Perron vector is the left eigenvector of `T_tau_dagger`."""
        c = self.core
        P = self.U @ Y
        Rii = np.einsum("ij,ij->i", P, self.U)[c.dst]
        # sum_e w_e r_e r_e' = U' M U with the sparse M = sum_e w_e (e_i - e_j)(e_i - e_j)':
        # O(|E| N + N^3) instead of O(|E| N^2)
        wgt = self.ca2 * Rii
        i, j = c.dst, c.src
        M = sp.coo_array(
            (np.concatenate([wgt, wgt, -wgt, -wgt]), (np.r_[i, j, i, j], np.r_[i, j, j, i])),
            shape=(c.n, c.n),
        ).tocsr()
        Bv = self.U.T @ (M @ self.U)
        Bv += self.s * self._sandwich(Y, transpose=True)  # T' Y T
        if self._bdt is not None:
            return self._bdt.solve(Bv)  # T' X + X T = Bv
        return solve_lyapunov_triangular(self.Tt_rev, Bv[::-1, ::-1])[::-1, ::-1]

    def shifted(self, Y, tau: float):
        """`(T_tau - I)(Y) / s = -tau A(Y)/s + tau^2 B(Y)/s` in these coordinates.

        Its rightmost eigenvalue `lambda` gives `rho(T_tau) = 1 + s lambda + O(s^2)` without
        forming `1 + s lambda` (which rounds to 1 when `s` is tiny): `rho(T_tau) < 1` near the
        threshold iff `lambda < 0`.
        """
        return -tau * (self.T @ Y + Y @ self.T.T) + (tau * tau) * self.b(Y)

    def memory_bytes(self, copies: int) -> int:
        return 8 * self.n1 * self.n1 * copies


# ------------------------------------------------------------------------------ JAX side


def iid_apply_jax(w, q, tau, S, *, n: int, src, dst):
    """JAX version of `IIDCore.apply` (dense `Lq`), differentiable in `w`, `q`, `tau`, `S`."""
    import jax
    import jax.numpy as jnp

    qa = q * w
    Lq = jnp.zeros((n, n), S.dtype).at[dst, dst].add(qa).at[dst, src].add(-qa)
    ca2 = (q - q * q) * w * w
    i, j = dst, src
    d = jax.ops.segment_sum(ca2 * (S[i, i] - S[i, j] - S[j, i] + S[j, j]), i, num_segments=n)
    LS = Lq @ S
    SL = S @ Lq.T
    X = S - tau * (LS + SL) + tau * tau * (Lq @ SL + jnp.diag(d))
    X = X - X.mean(axis=-1, keepdims=True)
    return X - X.mean(axis=-2, keepdims=True)


def markov_apply_jax(w, p, q, tau, X, *, n: int, src, dst):
    """JAX version of `MarkovCore.apply` on shape `(2,)*E + (n, n)`."""
    import jax.numpy as jnp

    E = len(src)
    Y = X
    for e in range(E):
        i, j = int(dst[e]), int(src[e])
        on = jnp.arange(2, dtype=X.dtype).reshape((1,) * e + (2,) + (1,) * (E - e - 1) + (1,))
        Y = Y.at[..., i, :].add(-tau * w[e] * on * (X[..., i, :] - X[..., j, :]))
    Z = Y
    for e in range(E):
        i, j = int(dst[e]), int(src[e])
        on = jnp.arange(2, dtype=X.dtype).reshape((1,) * e + (2,) + (1,) * (E - e - 1) + (1,))
        Z = Z.at[..., :, i].add(-tau * w[e] * on * (Y[..., :, i] - Y[..., :, j]))
    Z = Z - Z.mean(axis=-1, keepdims=True)
    Z = Z - Z.mean(axis=-2, keepdims=True)
    for e in range(E):
        P = jnp.stack([jnp.stack([1 - q[e], q[e]]), jnp.stack([p[e], 1 - p[e]])])
        Z = jnp.moveaxis(jnp.tensordot(P, Z, axes=([0], [e])), 0, e)
    return Z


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
