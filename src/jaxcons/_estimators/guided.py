"""The guided proposal as pure `jax.numpy` functions on path-minor arrays (`(N, T)` states).

The proposal of one step draws the random graph of that step given the current state `x`
(docs/theory/guided.md):

- **i.i.d., edge by edge** (`iid_edges_step`): `Q(b | x) ∝ P(b) U(x, b)` with
  `U(x, b) = V_{k+1}(W_b x) = (W_b x)' H (W_b x)`, `H = H_{k+1}`. With `u_e = L_e x =
  delta_e e_{i(e)}`, `delta_e = a_e (x_i - x_j)` for edge `e = (j, i)`, the conditional expectation
  over the bits not drawn yet is closed form:
  `E[U | b_1..b_e] = y' H y + s^2 sum_{f > e} q_f (1 - q_f) delta_f^2 H_{i(f) i(f)}`, with `y` the
  conditional mean of `W_b x`. Edge `e` is on with probability
  `q_e g_e(1) / (q_e g_e(1) + (1 - q_e) g_e(0))`; the product of these is exactly `Q(b | x)`.
  `O(|E| N + N^2)` per path-step (the `N^2` is one `H y`), one uniform word per edge.
- **Markov, by modes** (`markov_modes_step`): the next mode `t` with probability
  `∝ Pi(s, t) U_k^t(x)` (`s` the previous mode; the first mode from `mu(t) U_0^t(x0)`), with
  `U_k^t(x) = x' U_k^t x` from the table (the value of the future after step `k`). One word.

**Exact likelihood ratios.** A draw with probability `p` compares a uint32 word `w` with the
threshold `t = floor(p 2^32)`; its actual probability is `t / 2^32` (or `1 - t / 2^32`), and that
is the probability the log-likelihood ratio uses. The numerator uses the model's exact
probabilities. So the weights are the exact ratio of the actual sampling law and the model
(up to float64 rounding), whatever the precision of the proposal's own arithmetic.
All proposal arithmetic is float64 (the engine runs with float64 enabled).
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, UInt32

from .._engine.rng import Threefry, seed_key_words
from .._errors import InputError, ModelError
from .._kernels import consensus_step, open_uniform, step_values
from .._selfcheck import effective_sample_size
from .._simulation_result import SimulationResult
from .._spectral.errors import ProblemTooLargeError
from .._spectral.operators import host_params
from .._tail import TailTop
from .base import BLOCK, AbstractEstimator, Column, TileContext
from .proposals import iid_grouped_step, iid_nodes_step
from .surrogate import chain_tables
from .tables import (
    GROUPED_TABLE_DTYPE,
    IIDTables,
    check_table_memory,
    guided_tables,
    guided_tables_type,
)

TWO32 = 4294967296.0
#: Graphs with at most this many edges get the edge-by-edge loop unrolled; larger ones a loop
#: (partial unrolling measured slower than a plain loop). Read by `GuidedEstimator.build`
#: (the static field `unroll_edges`), never while tracing.
UNROLL_EDGES = 8
#: Graphs with at most this many nodes get the consensus update one row per node (one XLA loop
#: each); larger ones the gather + segment-sum form, whose program does not grow with N.
#: Read by `GuidedEstimator.build` (the static field `unroll_nodes`).
CONSENSUS_UNROLL_NODES = 16


def _quantize(p):
    """`(threshold, actual probability)` of a Bernoulli(`p`) draw by `w < floor(p 2^32)`."""
    thr = jnp.floor(jnp.clip(p, 0.0, 1.0) * TWO32)
    return thr, thr * (1.0 / TWO32)


def iid_edges_step(
    x: Float[Array, "N T"],
    H: Float[Array, "N N"],
    s,
    q: Float[Array, " E"],
    a: Float[Array, " E"],
    src: np.ndarray,
    dst: np.ndarray,
    words: UInt32[Array, "E T"] | None = None,
    forced: Bool[Array, "E T"] | None = None,
    delta=0.0,
    unroll: bool | None = None,
) -> tuple[Bool[Array, "E T"], Float[Array, " T"], Float[Array, " T"]]:
    """Draw the edge bits of one i.i.d. step from the guided proposal, edge by edge.

    **Arguments:**

    - `x`: shape `(N, T)`, the states (any float dtype; used in float64).
    - `H`: shape `(N, N)` float64, `H_{k+1}`.
    - `s`: the step size `s_k`. `q`, `a`: shape `(E,)` float64 on-probabilities and weights.
    - `src`, `dst`: the edges' endpoints (static NumPy arrays; `j -> i` is `(src, dst)`).
    - `words`: shape `(E, T)` uint32, one word per edge and path (sampling), or
    - `forced`: shape `(E, T)` bool: evaluate the proposal at these bits with the exact
      (unquantised) probabilities instead (tests, enumeration).
    - `delta`: the defensive term (a scalar, traced or not): `Q(b | x) ∝ P(b) (U(x, b) + delta)`.
    - `unroll`: unroll the loop over the edges (static; `None`: for at most `UNROLL_EDGES`
      edges). The same numbers either way.

    **Returns:** `(b, log_ratio, u)`: `b` shape `(E, T)` bool; `log_ratio` shape `(T,)`,
    `log P(b) - log Q(b | x)`; `u` shape `(T,)`, `E_P[U(x, b)] = V_k(x) - c_k(x)` (the
    normaliser).
    """
    x = x.astype(jnp.float64)
    E = int(len(src))
    s = jnp.asarray(s, jnp.float64)
    q = jnp.asarray(q, jnp.float64)
    dx = jnp.asarray(a, jnp.float64)[:, None] * (x[dst] - x[src])  # (E, T)
    hd = H[dst, dst]  # (E,)
    var = (q * (1.0 - q))[:, None] * dx * dx * hd[:, None] * (s * s)  # (E, T)
    tail = jnp.flip(jnp.cumsum(jnp.flip(var, 0), 0), 0)  # tail[e] = sum_{f >= e}
    tail = jnp.concatenate([tail[1:], jnp.zeros_like(tail[:1])], 0)  # sum_{f > e}
    y = x - s * jax.ops.segment_sum(q[:, None] * dx, dst, num_segments=x.shape[0])
    Hy = H @ y
    yHy = jnp.sum(y * Hy, 0)
    u0 = yHy + tail[0] + var[0] if E else yHy
    T = x.shape[1]
    if E == 0:
        return jnp.zeros((0, T), bool), jnp.zeros(T, jnp.float64), u0
    sample = forced is None
    picks = words if sample else forced  # (E, T)
    Hcols = H.T[np.asarray(dst)]  # (E, N): column i(e) of H (H is symmetric)
    # The rank-one update of `Hy` by edge e is applied one iteration late (carried `al`, `hcol`),
    # and edge e reads `Hy[i(e)]` as the not yet updated entry plus `al_{e-1} H[i(e), i(e-1)]`
    # (the same sum): the `(N, T)` update then only reads carried arrays, so XLA neither
    # recomputes the per-path chain for each of its N T entries nor copies `Hy` every edge.
    di = np.asarray(dst)
    hprev = H[di, np.concatenate([di[:1], di[:-1]])]  # (E,): H[i(e), i(e-1)] (unused at e = 0)
    xs = (jnp.asarray(di, jnp.int32), q, dx, tail, Hcols, hd, hprev, picks)

    def one(carry, xe):
        yHy, Hy, logr, al_prev, hcol_prev = carry
        i, qe, de, te, hcol, hii, hp, pick = xe
        al1 = s * (qe - 1.0) * de
        al0 = s * qe * de
        hyi = jax.lax.dynamic_index_in_dim(Hy, i, 0, keepdims=False) + al_prev * hp
        g1 = jnp.maximum(yHy + 2.0 * al1 * hyi + al1 * al1 * hii + te, 0.0) + delta
        g0 = jnp.maximum(yHy + 2.0 * al0 * hyi + al0 * al0 * hii + te, 0.0) + delta
        n1 = qe * g1
        z = n1 + (1.0 - qe) * g0
        p1 = jnp.where(z > 0, n1 / jnp.where(z > 0, z, 1.0), qe)
        if sample:
            thr, pa = _quantize(p1)
            b = pick.astype(jnp.float64) < thr
        else:
            b, pa = pick, p1
        pq = jnp.where(b, pa, 1.0 - pa)
        pp = jnp.where(b, qe, 1.0 - qe)
        logr = logr + (jnp.log(pp) - jnp.log(pq))
        al = jnp.where(b, al1, al0)
        yHy = yHy + 2.0 * al * hyi + al * al * hii
        Hy = Hy + al_prev[None, :] * hcol_prev[:, None]
        return (yHy, Hy, logr, al, hcol), b

    if unroll is None:  # direct calls; the estimator passes its static choice
        unroll = E <= UNROLL_EDGES
    unroll = E if unroll else 1
    zero = jnp.zeros(T, jnp.float64)
    init = (yHy, Hy, zero, zero, jnp.zeros(x.shape[0], jnp.float64))
    (_, _, logr, _, _), b = jax.lax.scan(one, init, xs, unroll=unroll)
    return b, logr, u0


def mode_bits(mode: Int[Array, " T"], num_edges: int) -> Bool[Array, "E T"]:
    """Edge bits of mode indices (edge 0 is the most significant bit)."""
    sh = jnp.arange(num_edges - 1, -1, -1, dtype=jnp.int32)[:, None]
    return ((mode[None, :] >> sh) & 1).astype(bool)


def markov_prior(prev, P: Float[Array, "E 2 2"], init_modes, num_edges: int):
    """Shape `(M, T)`: `Pi(prev, t)` for every mode `t` (`prev=None`: `init_modes[t]`)."""
    M = 1 << num_edges
    tb = mode_bits(jnp.arange(M, dtype=jnp.int32), num_edges).astype(jnp.int32)  # (E, M)
    if prev is None:
        return jnp.asarray(init_modes, jnp.float64)[:, None]
    sb = mode_bits(prev, num_edges).astype(jnp.int32)  # (E, T)
    out = None
    for e in range(num_edges):
        pe = P[e][sb[e][None, :], tb[e][:, None]]  # (M, T)
        out = pe if out is None else out * pe
    return out


def markov_modes_step(
    x: Float[Array, "N T"],
    U: Float[Array, "M N N"],
    prev: Int[Array, " T"] | None,
    P: Float[Array, "E 2 2"],
    init_modes: Float[Array, " M"],
    word: UInt32[Array, " T"] | None = None,
    forced: Int[Array, " T"] | None = None,
    first=None,
    delta=0.0,
):
    """Draw the mode of one Markov step from the guided proposal `∝ Pi(prev, t) x' U^t x`.

    **Arguments:** `x` shape `(N, T)`; `U` shape `(M, N, N)` (`U_k^t`); `prev` shape `(T,)`
    int32 previous modes (`None` at step 0: the law `init_modes`, shape `(M,)`); `P` shape
    `(E, 2, 2)` per-edge transition matrices (state 0 = off); `word` one uint32 per path
    (sampling) or `forced` modes (exact probabilities; tests); `first` (optional traced bool):
    use the initial law where true. `delta`: the defensive term (a scalar, traced or not):
    the proposal is `∝ Pi(prev, t) (x' U^t x + delta)`.

    **Returns:** `(mode, log_ratio, u)`, each shape `(T,)`: the drawn mode (int32),
    `log Pi(prev, mode) - log Q(mode)`, and the normaliser `sum_t Pi(prev, t) x' U^t x`.
    """
    x = x.astype(jnp.float64)
    E = int(P.shape[0])
    M = 1 << E
    T = x.shape[1]
    prior = jnp.broadcast_to(markov_prior(prev, P, init_modes, E), (M, T))
    if first is not None:  # a traced "this is step 0" flag: the initial law instead
        init = jnp.asarray(init_modes, jnp.float64)[:, None]
        prior = jnp.where(first, jnp.broadcast_to(init, (M, T)), prior)
    Ux = jnp.einsum("mij,jt->mit", U, x)
    val = jnp.maximum(jnp.sum(Ux * x[None], 1), 0.0) + delta  # (M, T)
    num = prior * val
    z = jnp.sum(num, 0)
    num = jnp.where(z[None, :] > 0, num, prior)
    zz = jnp.sum(num, 0)
    if forced is None:
        cum = jnp.cumsum(num, 0) / zz[None, :]
        C = jnp.floor(jnp.clip(cum, 0.0, 1.0) * TWO32)
        C = C.at[M - 1].set(TWO32)
        w = word.astype(jnp.float64)
        mode = jnp.sum((C <= w[None, :]).astype(jnp.int32), 0, dtype=jnp.int32)
        hi = jnp.take_along_axis(C, mode[None, :], 0)[0]
        lo = jnp.where(
            mode > 0, jnp.take_along_axis(C, jnp.maximum(mode - 1, 0)[None, :], 0)[0], 0.0
        )
        pq = (hi - lo) * (1.0 / TWO32)
    else:
        mode = forced.astype(jnp.int32)
        pq = jnp.take_along_axis(num, mode[None, :], 0)[0] / zz
    pp = jnp.take_along_axis(prior, mode[None, :], 0)[0]
    return mode, jnp.log(pp) - jnp.log(pq), z


# --------------------------------------------------------------------------- the estimator
#: i.i.d. graphs with `2^|E| N^2` at most this sample by modes (one word per step), larger ones
#: edge by edge. Measured on paper4 (`2^4 * 4^2 = 256`): by modes about 3x faster.
MODES_MAX_WORK = 4096
#: The constant defensive scheme (`defense="constant"`): `delta = DEFENSIVE * (K + 1)` added to
#: the value function in the proposal (`Q ∝ P (V_{k+1} + delta)`): the likelihood ratios are
#: then bounded, `L_k <= 1 + (K + 1) / delta` (see docs/theory/guided.md).
DEFENSIVE = 1.0
#: The decaying defensive scheme (`defense="decay"`, the default of the modes sampler):
#: `delta_k = DECAY * r_k` at step k, `r_k = sum_{j > k} w_j m_j` the expected value of the
#: future after step k (`K - k` for the cumulative target), so the defensive share of the
#: proposal stays about `DECAY / (1 + DECAY)` at every step instead of growing to nearly all of
#: it at the last steps (as a constant does). A share of one half: a smaller one leaves the
#: mid-horizon per-step intervals under-covering on the Markov paper4 case (a skewed estimate
#: at a few hundred paths; benchmarks/estimators.py measures the coverage per step).
DECAY = 1.0
#: The defensive schemes of `GuidedEstimator.build(defense=...)`.
DEFENSES = ("decay", "constant", "none")


def defense_terms(tables, scheme: str) -> np.ndarray:
    """Shape `(K,)` float64: the defensive term `delta_k` of each step under `scheme` (one of
    `DEFENSES`), non-increasing in k (what the bound `L_k (V_k + delta_k) <= V_0 + delta_0`
    needs)."""
    K = tables.steps
    if scheme == "none":
        return np.zeros(K)
    if scheme == "constant":
        return np.full(K, DEFENSIVE * (K + 1))
    if scheme == "decay":
        wm = np.asarray(tables.weights, np.float64) * np.asarray(tables.m, np.float64)
        after = np.cumsum(wm[::-1])[::-1]  # after[j] = sum_{i >= j} w_i m_i
        r = np.concatenate([after[1:], [0.0]])[:K]  # r_k = sum_{j > k} w_j m_j
        return DECAY * np.maximum.accumulate(r[::-1])[::-1]  # non-increasing despite rounding
    raise InputError(f"defense must be one of {', '.join(DEFENSES)}, got {scheme!r}")


#: i.i.d. graphs with at least this many nodes sample grouped by destination (`"grouped"`);
#: below, the rank-one update per edge costs no more than the grouped form's per-node reads.
GROUPED_MIN_NODES = 64
#: The samplers of `GuidedEstimator.build(sampler=...)`.
SAMPLERS = ("edges", "grouped", "nodes", "modes", "chain")
#: The grouped sampler's tile holds a few `(E, T)` float64 arrays per step: at most this many
#: edge-path entries per tile (the tile bound; a function of the graph only).
GROUPED_TILE_ENTRIES = 1 << 23
#: The nodes sampler forms each edge's values inside its loop from the `(N, T)` states: at most
#: this many node-path entries per tile keep them in cache (the tile bound; the graph only).
NODES_TILE_ENTRIES = 1 << 17


def default_defense(tables, sampler: str) -> str:
    """The defensive scheme: `"decay"` for the cumulative target with the modes sampler (small
    graphs, where a few modes reach or nearly reach consensus and, without a defensive term,
    rare large weights skew the per-step estimates; the constant `"constant"` fixes that at
    several times the variance, the decaying one at a fraction of it: benchmarks/estimators.py
    measures both). `"none"` for the edge-by-edge samplers (large graphs, where the coverage
    holds without it and a defensive term costs variance) and for `target="last"` (whose zero
    variance needs the exact value function)."""
    if tables.target != "all" or sampler != "modes":
        return "none"
    return "decay"


def default_sampler(tables_type, n: int, num_edges: int) -> str:
    """`"modes"` where the model's mode depends on the previous one (`tables_type.mode_dependent`:
    the Markov model) and for small i.i.d. graphs; else `"grouped"` (edge by edge grouped by
    destination, `H y` by matrix products: `proposals.iid_grouped_step`) on graphs with at
    least `GROUPED_MIN_NODES` nodes, `"edges"` (edge by edge, one rank-one update of `H y` per
    edge) below. `"nodes"` (`proposals.iid_nodes_step`, the same law, each edge's values formed
    in the loop) is there on request: its results are not yet bitwise the same for every
    device count, so it is not a default."""
    small = num_edges <= 12 and (1 << num_edges) * n * n <= MODES_MAX_WORK
    if tables_type.mode_dependent or small:
        return "modes"
    return "grouped" if n >= GROUPED_MIN_NODES else "edges"


def model_sampler(model) -> str:
    """The sampler `GuidedEstimator.build` takes by default for `model` with the exact tables
    where they are feasible: `"modes"` or `"chain"` (Markov: by modes where all `2^|E|` modes
    fit `MARKOV_MAX_WORK`), else `default_sampler`."""
    tables_type = guided_tables_type(model)
    n, E = model.graph.n, model.graph.num_edges
    if tables_type.mode_dependent:
        return "modes" if (1 << min(E, 62)) * n * n <= MARKOV_MAX_WORK else "chain"
    return default_sampler(tables_type, n, E)


def guided_generator(model) -> str:
    """The generator `rng="auto"` takes for a guided run of `model`: `"threefry2x32-20"` where
    the proposal samples whole modes (one word per path-step), `"xoshiro128++"` where it draws
    edge by edge (one word per edge and path-step: there the words are a large share of the
    step, and xoshiro128++ costs a fraction of Threefry's operations). Either keeps every word
    a function of `(seed, path, step, word)`; a function of the model only."""

    try:
        sampler = model_sampler(model)
    except (AttributeError, ModelError):  # no guided tables: the plain fallback's generator
        return "threefry2x32-20"
    return "threefry2x32-20" if sampler == "modes" else "xoshiro128++"


#: Block columns of the guided estimator (all float64; `L` the path's likelihood ratio).
GUIDED_COLUMNS = (
    ("n", "sum"),  # paths with a finite state
    ("X", "sum"),  # L X
    ("X_sq", "sum"),  # (L X)^2
    ("X2", "sum"),  # L X^2
    ("X2_sq", "sum"),  # (L X^2)^2
    ("d2", "sum"),  # L ||d||^2
    ("d2_sq", "sum"),  # (L ||d||^2)^2
    ("above", "sum"),  # L 1{not X <= eps} (non-finite paths included)
    ("above_sq", "sum"),  # (L 1{not X <= eps})^2
    ("max_X2", "max"),  # largest L X^2
    ("max_d2", "max"),  # largest L ||d||^2
)


def weighted_columns(v0, d2, logw, eps, valid=None) -> dict:
    """The guided block columns of one step (`GUIDED_COLUMNS`, and the `"top"` column
    `tail_d2`), each shape `(T,)` float64, from `(v0, d2) = step_values(x, valid)` (`X` or -1
    where a path is not used, `||d||^2`) and the log-likelihood ratios `logw`. Unused paths
    (padding, non-finite) contribute 0 to the moments.
    `frac_below_eps` is estimated as `1 - mean(L 1{not X <= eps})`: the proposal may never lead
    to an exact consensus state that the model reaches (such a state has no future value), so
    the indicator of `X <= eps` itself is not weighted unbiasedly, its complement is. A real
    path (`valid`; default: the used ones) whose state is not finite is not within `eps`: it
    counts in the complement with its weight.
    """
    used = v0 >= 0
    X = jnp.maximum(v0, 0).astype(jnp.float64)
    L = jnp.where(used, jnp.exp(logw), 0.0)
    lx, lx2, ld2 = L * X, L * X * X, L * d2
    real = used if valid is None else valid
    above = jnp.where(real & ~(used & (X <= eps)), jnp.exp(logw), 0.0)
    return {
        "n": used.astype(jnp.float64),
        "X": lx,
        "X_sq": lx * lx,
        "X2": lx2,
        "X2_sq": lx2 * lx2,
        "d2": ld2,
        "d2_sq": ld2 * ld2,
        "above": above,
        "above_sq": above * above,
        "max_X2": lx2,
        "max_d2": ld2,
        "tail_d2": ld2,
    }


class GuidedMoments:
    """Host-side accumulator of the guided block columns (float64 running sums, block order).

    Sums over blocks are added one block after the other in increasing block order, so the
    totals (and everything derived from them) are bitwise the same for any chunking.
    """

    names = tuple(name for name, _ in GUIDED_COLUMNS)

    def __init__(self, steps: int, tail_keep: int = 0):
        self.tot = {name: np.zeros(steps + 1) for name in self.names}
        self.paths_done = 0
        self.blocks_done = 0
        #: The largest `L ||d||^2` entries of every step (`jaxcons._tail.TailTop`), or None.
        self.tail = TailTop(steps, tail_keep) if tail_keep else None

    def merge(self, blocks: dict, valid) -> None:
        if "tail_d2" in blocks and self.tail is not None:
            self.tail.merge(blocks["tail_d2"])
        nb = None
        for name, op in GUIDED_COLUMNS:
            b = np.asarray(blocks[name], np.float64)  # (S, nb)
            nb = b.shape[1]
            t = self.tot[name]
            if op == "max":
                if nb:
                    t = np.maximum(t, b.max(axis=1))
            elif nb:  # left to right, one block after the other (np.cumsum is sequential)
                t = np.cumsum(np.concatenate([t[:, None], b], axis=1), axis=1)[:, -1]
            self.tot[name] = t
        self.paths_done += int(np.sum(valid))
        self.blocks_done += int(nb or 0)

    def arrays(self) -> dict:
        out = {f"g_{k}": v for k, v in self.tot.items()}
        out["counters"] = np.array([self.paths_done, self.blocks_done], dtype=np.int64)
        if self.tail is not None:
            out["tail_top"] = self.tail.top
        return out

    @classmethod
    def from_arrays(cls, d):
        steps = np.asarray(d["g_n"]).shape[0] - 1
        top = np.array(d["tail_top"], np.float64) if "tail_top" in d else None
        acc = cls(steps, 0 if top is None else top.shape[1])
        if top is not None:
            acc.tail.top = top
        acc.tot = {k: np.array(d[f"g_{k}"], np.float64) for k in cls.names}
        c = np.asarray(d["counters"])
        acc.paths_done, acc.blocks_done = int(c[0]), int(c[1])
        return acc

    def summary(self, paths: int) -> dict:
        """Means, standard errors, `frac_below_eps`, `ess` (derived from the mean and standard
        error of `L ||d||^2`: `jaxcons._selfcheck.effective_sample_size`), maxima (arrays
        `(steps+1,)`)."""
        t = self.tot
        n = t["n"]
        out = {}
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for q in ("X", "X2", "d2"):
                mean = np.where(n > 0, t[q] / n, np.nan)
                var = (t[q + "_sq"] - n * mean * mean) / (n - 1)
                se = np.sqrt(np.maximum(var, 0.0) / n)
                out["mean_" + q] = mean
                out["se_" + q] = np.where(n > 1, se, np.nan)
            # a probability: the complement's weighted mean, clipped to [0, 1], and its standard
            # error over all the paths (a non-finite path counts in the complement)
            above = t["above"] / paths
            var = (t["above_sq"] - paths * above * above) / max(paths - 1, 1)
            frac = np.clip(1.0 - above, 0.0, 1.0)
            se_frac = np.sqrt(np.maximum(var, 0.0) / paths)
            # no finite path: none is within eps (whatever the weights of the broken proposal)
            none = n == 0
            out["frac_below_eps"] = np.where(none, 0.0, frac)
            out["se_frac_below_eps"] = np.where(none, 0.0, se_frac)
        out["ess"] = effective_sample_size(n, out["mean_d2"], out["se_d2"])
        out["n_finite"] = n
        out["max_X2"], out["max_d2"] = t["max_X2"].copy(), t["max_d2"].copy()
        return out


class GuidedEstimator(AbstractEstimator):
    """Guided importance sampling of the moments along the exact second-moment recursion.

    Every path draws its random graphs from the proposal (`iid_edges_step`, `markov_modes_step`)
    and carries its float64 log-likelihood ratio; the block columns are `GUIDED_COLUMNS`.
    Build it with `GuidedEstimator.build`.

    **Defensive term.** The proposal of step `k` is `Q ∝ P (V_{k+1} + delta_k)`. The default
    with the modes sampler (small graphs, `default_defense`) is the decaying
    `delta_k = DECAY * r_k`, `r_k = sum_{j > k} w_j m_j` the expected value of the future after
    step `k` (`defense="decay"`); the constant `delta = DEFENSIVE * (K + 1)` of
    `defense="constant"` has several times its variance; the edge-by-edge samplers take none.
    Any non-negative `delta_k` keeps the weights the exact likelihood ratios (unbiased); a
    non-increasing one keeps the bound `L_k (V_k(x_k) + delta_{k-1}) <= V_0(x_0) + delta_0`
    (docs/theory/guided.md).
    """

    # its step is heavy, its program large: the columns reduced stacked (cycle:32: 70 compiled
    # kernels instead of 78; with the segment-sum update, compilation ~0.6x in paired runs)
    stack_columns: ClassVar[bool] = True

    graph: Any
    q: Any  # (E,) float64 on-probabilities (i.i.d.) / recovery (Markov)
    a: Any  # (E,) float64 weights
    P: Any  # (E, 2, 2) Markov transition matrices or None
    init_modes: Any  # (M,) or None
    x0: Any  # (N,) or zeros for random initial states
    table: Any  # (K, N, N) H_{k+1} (i.i.d.) or (K, M, N, N) U_k (Markov)
    s64: Any  # (K,) float64 step sizes
    m: Any  # (K+1,) float64 exact E||d(k)||^2 (reported with the result)
    mode_dependent: bool = eqx.field(static=True)  # the prior of a mode depends on the previous
    sampler: str = eqx.field(static=True)  # one of SAMPLERS
    delta: float = eqx.field(static=True)  # defensive constant added to the value function
    steps: int = eqx.field(static=True)
    x_init: str = eqx.field(static=True)
    eps: float = eqx.field(static=True)
    dtype: Any = eqx.field(static=True)
    src: tuple = eqx.field(static=True)
    dst: tuple = eqx.field(static=True)
    #: The tail diagnostic's plan `(lanes, m, keep)` (`jaxcons._tail.tail_plan`); lanes 0: none.
    tail: tuple = eqx.field(static=True, default=(0, 0, 0))
    #: (K,) float64 per-step defensive terms `delta_k` of the proposal `Q ∝ P (V_{k+1} +
    #: delta_k)` (non-increasing in k), or None: the constant `delta` (static)
    defense: Any = None
    #: The defensive scheme (`DEFENSES`); with `"decay"`, `delta` holds `DECAY`
    defense_name: str = eqx.field(static=True, default="constant")
    #: Program-form switches, chosen in `build` from the graph's size (`UNROLL_EDGES`,
    #: `CONSENSUS_UNROLL_NODES`): static, so part of the compiled program's cache key.
    unroll_edges: bool = eqx.field(static=True, default=False)
    unroll_nodes: bool = eqx.field(static=True, default=False)

    @classmethod
    def build(
        cls,
        model,
        tables,
        *,
        x_init="fixed",
        x0=None,
        eps=1e-6,
        dtype=jnp.float32,
        sampler=None,
        delta=None,
        defense=None,
    ):
        """The estimator for `model` with the exact `tables` (`guided_tables`).

        `sampler`: i.i.d. only, `"edges"` (edge by edge, any `|E|`), `"nodes"` / `"grouped"`
        (edge by edge by destination, `H y` by matrix products: large graphs) or `"modes"`
        (all `2^|E|` modes with one word per step: small graphs); default `default_sampler`.
        The Markov model always samples by modes. `defense`: the defensive scheme of the
        proposal `Q ∝ P (V_{k+1} + delta_k)`, one of `DEFENSES` (`defense_terms`; default
        `default_defense`); `delta`: a constant `delta_k = delta` instead (then `defense` must
        be None).
        """

        prm = host_params(model, "the guided estimator")
        K = tables.steps
        chain = not getattr(tables, "exact", True)  # surrogate tables: the per-edge chains
        if sampler is None:
            sampler = "chain" if chain else default_sampler(type(tables), prm.n, prm.num_edges)
        if tables.mode_dependent:
            sampler = "modes"
        if chain:
            sampler = "chain"
        if sampler not in SAMPLERS:
            raise InputError(f"sampler must be one of {', '.join(SAMPLERS)}, got {sampler!r}")
        if chain:  # float32 table where the grouped proposal's products pay
            big = prm.n >= GROUPED_MIN_NODES
            table, P, init = tables.proposal_inputs(prm, sampler, GROUPED_TABLE_DTYPE if big
                                                    else np.float64)  # fmt: skip
        else:
            table, P, init = tables.proposal_inputs(prm, sampler)
        x0a = np.zeros(prm.n) if x0 is None else np.asarray(x0, np.float64)
        if delta is not None:
            if defense is not None:
                raise InputError("give the defensive term as delta or as defense, not both")
            dl, terms, name = float(delta), None, "constant"
            if not (np.isfinite(dl) and dl >= 0):
                raise InputError(f"delta must be a finite number >= 0, got {delta!r}")
        else:
            name = default_defense(tables, sampler) if defense is None else defense
            steps_delta = defense_terms(tables, name)
            if name in ("none", "constant"):  # one static constant: the program stays the same
                dl, terms = float(steps_delta[0]) if K else 0.0, None
            else:
                dl, terms = DECAY, steps_delta
        return cls(
            graph=model.graph,
            q=prm.q,
            a=prm.w,
            P=P,
            init_modes=init,
            x0=x0a,
            table=table,
            s64=np.asarray(tables.step_sizes, np.float64),
            m=np.asarray(tables.m, np.float64) if not chain else None,
            mode_dependent=tables.mode_dependent,
            sampler=sampler,
            delta=dl,
            defense=terms,
            defense_name=name,
            steps=K,
            x_init=x_init,
            eps=float(eps),
            dtype=jnp.dtype(dtype),
            src=tuple(int(v) for v in prm.src),
            dst=tuple(int(v) for v in prm.dst),
            unroll_edges=len(prm.src) <= UNROLL_EDGES,
            unroll_nodes=model.graph.n <= CONSENSUS_UNROLL_NODES,
        )

    def num_steps(self) -> int:
        return self.steps

    @property
    def layout(self) -> str:
        """What ran, for the metadata and the checkpoint's fingerprint: the sampler, the dtype
        of the table it reads and the defensive constant."""
        dt = np.dtype(self.table.dtype).name
        if self.defense is None:
            return f"guided-{self.sampler} (table {dt}, delta {self.delta:g})"
        return f"guided-{self.sampler} (table {dt}, delta {self.defense_name} {self.delta:g})"

    def step_delta(self, k: int) -> float:
        """`delta_k`, the defensive term of step `k` (`0 <= k < steps`)."""
        return float(self.delta if self.defense is None else np.asarray(self.defense)[k])

    def inputs(self):
        if self.defense is None:
            return (jnp.asarray(self.table), jnp.asarray(self.s64))
        return (jnp.asarray(self.table), jnp.asarray(self.s64), jnp.asarray(self.defense))

    def columns(self):
        cols = tuple(Column(name, op) for name, op in GUIDED_COLUMNS)
        return cols + ((Column("tail_d2", "top"),) if self.tail_lanes else ())

    @property
    def tail_lanes(self) -> int:
        """Entries per block of the `"top"` column `tail_d2` (`L ||d||^2`): 0 for none."""
        return int(self.tail[0])

    def tile_bounds(self):
        if self.mode_dependent:  # the (M, N, T) values of all modes stay small
            m, n = self.table.shape[1], self.table.shape[-1]
            hi = max(BLOCK, min(8192, 1 << max(0, (int(2**22 // (m * n))).bit_length() - 1)))
            return (BLOCK, hi)
        if self.sampler == "nodes":
            n = max(1, self.graph.n)
            hi = 1 << max(0, (NODES_TILE_ENTRIES // n).bit_length() - 1)
            return (BLOCK, max(BLOCK, min(8192, hi)))
        if self.sampler in ("grouped", "chain"):
            E = max(1, len(self.src))
            hi = 1 << max(0, (GROUPED_TILE_ENTRIES // E).bit_length() - 1)
            return (BLOCK, max(BLOCK, min(8192, hi)))
        return (BLOCK, 8192)

    def _initial_states(self, ctx):
        n = self.x0.shape[0]
        t = ctx.index.shape[0]
        if self.x_init == "fixed":
            return jnp.broadcast_to(jnp.asarray(self.x0, self.dtype)[:, None], (n, t))
        w0, w1 = ctx.rng.node_words(ctx.key, ctx.index, n)
        u = open_uniform(w0, w1, self.dtype)
        if self.x_init == "uniform":
            return u.astype(self.dtype)
        from jax.scipy.special import ndtri

        return ndtri(u).astype(self.dtype)

    def init(self, ctx):
        x = self._initial_states(ctx)
        t = ctx.index.shape[0]
        logw = jnp.zeros(t, jnp.float64)
        if self.sampler == "chain":  # the current edge states (E, T); unused at step 0
            mode = jnp.zeros((len(self.src), t), bool)
        else:
            mode = jnp.zeros(t, jnp.int32)
        state = (x, logw, mode, ctx.rng.init(ctx.key, ctx.index))
        return state, (step_values(x, ctx.valid), logw)

    def observe(self, ctx, obs):
        (v0, d2), logw = obs
        return weighted_columns(v0, d2, logw, self.eps, ctx.valid)

    def step(self, ctx, state, k, xs_k):
        x, logw, mode, rng_state = state
        if self.defense is None:  # the constant defensive term (static)
            (tab, s), dl = xs_k, self.delta
        else:  # this step's `delta_k`
            tab, s, dl = xs_k
        E = len(self.src)
        if self.sampler == "chain":  # Markov edges given the current ones, a surrogate value
            words, rng_state = ctx.rng.word_array(rng_state, ctx.key, ctx.index, k, E)
            P = jnp.asarray(self.P, jnp.float64)
            nxt = jnp.where(mode, P[:, 1, 1][:, None], P[:, 0, 1][:, None])  # P(on | current)
            pon = jnp.where(k == 0, jnp.asarray(self.init_modes, jnp.float64)[:, None], nxt)
            b, lr, _ = iid_grouped_step(
                x,
                tab,
                s,
                pon,
                self.a,
                np.array(self.src),
                np.array(self.dst),
                words,
                delta=dl,
                gemm_dtype=tab.dtype,
            )
            mode = b
        elif self.sampler in ("edges", "grouped", "nodes"):
            words, rng_state = ctx.rng.word_array(rng_state, ctx.key, ctx.index, k, E)
            if self.sampler == "edges":
                b, lr, _ = iid_edges_step(
                    x,
                    tab,
                    s,
                    self.q,
                    self.a,
                    np.array(self.src),
                    np.array(self.dst),
                    words,
                    delta=dl,
                    unroll=self.unroll_edges,
                )
            elif self.sampler == "nodes":  # by destination node
                b, lr, _, _ = iid_nodes_step(
                    x,
                    tab,
                    s,
                    self.q,
                    self.a,
                    np.array(self.src),
                    np.array(self.dst),
                    words,
                    delta=dl,
                    gemm_dtype=tab.dtype,
                )
            else:  # by destination blocks, `H y` by matrix products in the table's dtype
                b, lr, _ = iid_grouped_step(
                    x,
                    tab,
                    s,
                    self.q,
                    self.a,
                    np.array(self.src),
                    np.array(self.dst),
                    words,
                    delta=dl,
                    gemm_dtype=tab.dtype,
                )
            if E <= 30:  # the mode index, recorded for `run_tile` (edge 0 most significant)
                mode = sum(b[e].astype(jnp.int32) << (E - 1 - e) for e in range(E))
        else:
            words, rng_state = ctx.rng.words(rng_state, ctx.key, ctx.index, k, 1)
            if self.mode_dependent:
                mode, lr, _ = markov_modes_step(
                    x,
                    tab,
                    mode,
                    self.P,
                    self.init_modes,
                    words[0],
                    first=k == 0,
                    delta=dl,
                )
            else:  # i.i.d. by modes: the prior is the law P(t) at every step
                mode, lr, _ = markov_modes_step(
                    x, tab, None, self.P, self.init_modes, words[0], delta=dl
                )
            b = mode_bits(mode, E)
        logw = logw + jnp.where(ctx.valid, lr, 0.0)
        xn = consensus_step(self.graph, x, b, s.astype(x.dtype), unroll=self.unroll_nodes)
        return (xn, logw, mode, rng_state), (step_values(xn, ctx.valid), logw)

    def accumulator(self):
        return GuidedMoments(self.steps, tail_keep=int(self.tail[2]))

    def accumulator_from_arrays(self, d):
        return GuidedMoments.from_arrays(d)


@jax.jit
def _run_tile_jit(est, ctx):
    state, obs0 = est.init(ctx)

    obs0 = est.observe(ctx, obs0)

    def body(st, kx):
        k, xs = kx
        st, ob = est.step(ctx, st, k, xs)
        return st, (est.observe(ctx, ob), st[1], st[0], st[2])

    ks = jnp.arange(est.num_steps(), dtype=jnp.uint32)
    _, (obs, lw, xs, modes) = jax.lax.scan(body, state, (ks, est.inputs()))
    obs = {n: jnp.concatenate([obs0[n][None], obs[n]]) for n in obs0}
    lw = jnp.concatenate([state[1][None], lw])
    xs = jnp.concatenate([state[0][None], xs])
    return obs, lw, xs, modes


def run_tile(est: GuidedEstimator, seed: int, paths: int, rng=None):
    """Run `est` on the paths `0..paths-1` in one tile, without the engine (tests, debugging).

    **Returns:** `(obs, logw, x, modes)`: `obs` a dict of per-step per-path columns, each shape
    `(steps+1, paths)`; `logw` shape `(steps+1, paths)`, the log-likelihood ratio carried to
    each step; `x` shape `(steps+1, N, paths)` the states; `modes` shape `(steps, paths)` the
    Markov modes drawn at steps `0..steps-1` (zeros for the i.i.d. model).
    """

    rng = Threefry(20) if rng is None else rng
    with jax.enable_x64(True):
        key = jnp.asarray(seed_key_words(seed), jnp.uint32)
        idx = jnp.arange(paths, dtype=jnp.uint32)
        ctx = TileContext(key, idx, jnp.ones(paths, bool), rng)
        obs, lw, xs, modes = _run_tile_jit(est, ctx)
        obs = {n: np.asarray(v) for n, v in obs.items()}
        return obs, np.asarray(lw), np.asarray(xs), np.asarray(modes)


#: Paths per tile of `replicate_d2` (whole replicates).
REPLICATE_TILE = 1 << 12


@functools.partial(jax.jit, static_argnums=2)
def _replicate_sums_jit(est, ctx, n: int):
    state, _ = est.init(ctx)

    def body(st, kx):
        k, xs = kx
        st, ((_, d2), logw) = est.step(ctx, st, k, xs)
        c = (jnp.exp(logw) * d2).reshape(-1, n)
        return st, (jnp.sum(c, 1), jnp.sum(c * c, 1))

    ks = jnp.arange(est.num_steps(), dtype=jnp.uint32)
    _, out = jax.lax.scan(body, state, (ks, est.inputs()))
    return out


def replicate_d2(est: GuidedEstimator, seed: int, replicates: int, paths_each: int, rng=None):
    """Independent replicates of the guided estimate of `E||d(k)||^2` (coverage studies).

    Replicate `r` is the paths `r n .. (r + 1) n - 1` (`n = paths_each`) of the run `seed`,
    run in tiles of whole replicates (at most `REPLICATE_TILE` paths), only `L ||d||^2` reduced.

    **Returns:** `(mean, se)`, each shape `(steps, replicates)` float64: each replicate's
    estimate of `E||d(k)||^2`, `k = 1..steps`, and its standard error.
    """
    rng = Threefry(20) if rng is None else rng
    n = int(paths_each)
    per = max(1, REPLICATE_TILE // n)
    s1, s2 = [], []
    with jax.enable_x64(True):
        key = jnp.asarray(seed_key_words(seed), jnp.uint32)
        for r0 in range(0, replicates, per):
            r = min(per, replicates - r0)
            idx = jnp.arange(r0 * n, (r0 + r) * n, dtype=jnp.uint32)
            a, b = _replicate_sums_jit(est, TileContext(key, idx, jnp.ones(r * n, bool), rng), n)
            s1.append(np.asarray(a))
            s2.append(np.asarray(b))
    s1, s2 = np.concatenate(s1, 1), np.concatenate(s2, 1)
    mean = s1 / n
    se = np.sqrt(np.maximum(s2 - n * mean * mean, 0.0) / (n - 1) / n)
    return mean, se


# --------------------------------------------------------------------- simulate() plumbing
#: Largest per-path-step work `2^|E| N^2` of the Markov proposal (all modes are evaluated).
MARKOV_MAX_WORK = 1 << 20


def guided_feasible(
    model, steps: int, *, keep: int, x_init: str, x0, exact: str = "auto", chain: bool = False
):
    """`None` if the guided estimator can run, else the reason why not (one sentence); a
    function of the arguments only (`MARKOV_MAX_WORK`, `tables.TABLE_BUDGET_BYTES`).

    `chain=True`: the Markov model guided edge by edge with the surrogate value function
    (`surrogate.chain_tables`: `(K+1) N^2` numbers, no mode tables)."""

    if keep:
        return "keep_paths > 0 asks for real sample paths (the guided paths are weighted)"
    if exact == "off":
        return "exact='off' rules out the exact recursion the guided estimator is built on"

    try:
        tables_type = guided_tables_type(model)
    except (AttributeError, ModelError):
        return f"the guided estimator supports IIDModel and MarkovModel, not {type(model).__name__}"
    n, E = model.graph.n, model.graph.num_edges
    if chain:
        if not tables_type.mode_dependent:
            return "the surrogate-guided proposal is for MarkovModel"
        tables_type = IIDTables  # the surrogate's table: one N x N matrix per step
    if tables_type.mode_dependent and (1 << min(E, 62)) * n * n > MARKOV_MAX_WORK:
        return (
            f"the Markov proposal evaluates all 2^|E| modes per path and step: 2^{E} * {n}^2 = "
            f"{(1 << min(E, 62)) * n * n:.3g} operations, more than {MARKOV_MAX_WORK}"
        )
    try:
        check_table_memory(tables_type, n, E, steps)
    except ProblemTooLargeError as exc:
        return str(exc)
    if x_init == "fixed":
        x = np.asarray(x0, np.float64)
        if np.ptp(x) == 0:
            return "x0 is a consensus state (every moment is 0 at every step)"
    return None


def choose(model, schedule, steps, *, estimator, exact, x_init, x0, eps, dtype, keep):
    """The estimator `simulate` runs: `(GuidedEstimator or None, name, notes, tables)`.

    `estimator="auto"`: guided wherever `guided_feasible` says it can run, plain otherwise (with
    the reason in the notes); `"guided"`: guided or an `InputError` with the reason; `"plain"`:
    `None` (the caller builds the plain estimator).
    """

    if estimator == "plain":
        return None, "plain", [], None
    kw = dict(keep=keep, x_init=x_init, x0=x0, exact=exact)
    why = guided_feasible(model, steps, **kw)
    chain = False
    if why is not None and guided_feasible(model, steps, chain=True, **kw) is None:
        chain, modes_why = True, why  # Markov, mode tables infeasible: the per-edge chains
        why = None
    if why is not None:
        if estimator == "guided":
            raise InputError(f"estimator='guided' cannot run here: {why}; use estimator='plain'")
        return None, "plain", [f"estimator: plain Monte Carlo (auto): {why}"], None
    if x_init == "fixed":  # the initial state as the kernels hold it (state dtype)
        x0 = np.asarray(np.asarray(x0, dtype), np.float64)
    if chain:
        tables = chain_tables(model, schedule, steps, x_init=x_init, x0=x0)
        note = (
            "estimator: guided importance sampling, Markov edges drawn edge by edge with a "
            f"surrogate value function (the exact mode tables are infeasible: {modes_why}); "
            "unbiased, but its error bars are not bounded by an exact value function"
        )
    else:
        tables = guided_tables(model, schedule, steps, x_init=x_init, x0=x0)
        note = (
            "estimator: guided importance sampling (auto: the exact second-moment recursion is "
            "feasible here, and the guided error bars stay honest at every step)"
            if estimator == "auto"
            else "estimator: guided importance sampling"
        )
    est = GuidedEstimator.build(model, tables, x_init=x_init, x0=x0, eps=eps, dtype=dtype)
    return est, "guided", [note], tables


def guided_result(acc: GuidedMoments, paths: int, metadata: dict, notes, m):
    """The `SimulationResult` of a guided run; `m` the exact `E||d(k)||^2` (the tables')."""

    out = acc.summary(paths)
    n = out["n_finite"]
    nonfinite = paths - n
    bad = np.flatnonzero(nonfinite > 0)
    first = int(bad[0]) if bad.size else None
    warns = list(notes)
    if first is not None:
        warns.append(
            f"non-finite states (overflow) from step {first} on; at the last step "
            f"{float(nonfinite[-1] / paths):.3g} of the paths are non-finite. mean_* and se_* "
            "at those steps are over the finite paths only (see n_finite)"
        )
    # m None: a surrogate-guided run, whose tables are not the exact moments (the self-check
    # computes them where it can)
    m = None if m is None else np.asarray(m, np.float64)
    N = int(metadata["graph"]["n"])
    return SimulationResult(
        k=np.arange(n.shape[0]),
        mean_X=out["mean_X"],
        se_X=out["se_X"],
        mean_X2=out["mean_X2"],
        se_X2=out["se_X2"],
        mean_d2=out["mean_d2"],
        se_d2=out["se_d2"],
        frac_below_eps=out["frac_below_eps"],
        n_finite=n.astype(np.int64),
        frac_nonfinite=nonfinite / paths,
        first_nonfinite_step=first,
        max_X2=out["max_X2"],
        max_d2=out["max_d2"],
        trajectories=None,
        warnings=tuple(warns),
        metadata=metadata,
        estimator="guided",
        ess=out["ess"],
        exact_d2=m,
        exact_X2_lo=None if m is None else m / N,
        exact_X2_hi=None if m is None else 2.0 * m,
        se_frac_below_eps=out["se_frac_below_eps"],
        k_hat=None if acc.tail is None else acc.tail.khat(acc.tail.keep - 1),
    )
