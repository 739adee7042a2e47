"""The guided importance-sampling estimator (`GuidedEstimator`): every path draws its random
graphs from a proposal guided by the exact value function (docs/theory/guided.md) and carries
its float64 log-likelihood ratio.

The proposals: `guided_edges` (edge by edge), `proposals` (by destination: `"nodes"`,
`"grouped"`), `guided_modes` (whole modes); which one runs: `guided_dispatch`; the columns and
their accumulator: `guided_moments`. All proposal arithmetic is float64 (the engine runs with
float64 enabled).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._engine.core import (
    COMPILER_OPTIONS,
    compiler_options,
    lane_maxima,
    split_columns,
    tail_lanes,
)
from .._engine.reduce import block_partials, join_lanes
from .._errors import InputError
from .._kernels import consensus_step, open_uniform, step_values
from .._spectral.operators import host_params
from . import guided_dispatch as dispatch
from . import proposals
from .base import BLOCK, AbstractEstimator, Column, run_operand
from .guided_edges import UNROLL_EDGES
from .guided_modes import markov_modes_step, mode_bits
from .guided_moments import GUIDED_COLUMNS, GuidedMoments, weighted_columns
from .tables import GROUPED_TABLE_DTYPE

#: Graphs with at most this many nodes get the consensus update one row per node (one XLA loop
#: each); larger ones the gather + segment-sum form, whose program does not grow with N.
#: Read by `GuidedEstimator.build` (the static field `unroll_nodes`).
CONSENSUS_UNROLL_NODES = 16
#: XLA's CPU compiler hands some dot products and reductions to a kernel library (YNNPACK) or
#: compiles them itself depending on the operands' layouts, which follow the rest of the
#: program (the device count's `shard_map` changes them); the two sum in different orders. The
#: guided programs compile every operation with XLA's own kernels: the same numbers for every
#: device count.
LIBRARY_OFF = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.lru_cache(maxsize=1)
def guided_compiler_options() -> dict:
    """The engine's `compiler_options()` with `LIBRARY_OFF`, if this XLA knows that option
    (probed once on a trivial program; an XLA without it has no such library to avoid). The
    engine's own options are probed together with it first (one trivial compilation where
    this XLA knows them all), on their own only if that fails."""

    def accepts(opts):
        try:
            jax.jit(lambda v: v + 1, compiler_options=opts).lower(np.float32(0)).compile()
        except Exception:  # noqa: BLE001 - an older or other XLA
            return False
        return True

    every = dict(COMPILER_OPTIONS, **LIBRARY_OFF)
    if accepts(every):
        return every
    opts = dict(compiler_options(), **LIBRARY_OFF)
    return opts if accepts(opts) else compiler_options()


class GuidedEstimator(AbstractEstimator):
    """Guided importance sampling of the moments along the exact second-moment recursion.

    Every path draws its random graphs from the proposal (`iid_edges_step`, `markov_modes_step`)
    and carries its float64 log-likelihood ratio; the block columns are `GUIDED_COLUMNS`.
    Build it with `GuidedEstimator.build`.

    **Defensive term.** The proposal of step `k` is `Q ∝ P (V_{k+1} + delta_k)`. The default
    with the modes sampler (small graphs, `default_defense`) is, for the i.i.d. model,
    `defense="terminal"`: `V` the value function of the cumulative target with the last step
    weighted `TERMINAL` times (`proposal_tables`) and the decaying
    `delta_k = TERMINAL_DECAY * r_k`, `r_k = sum_{j > k} w_j m_j` the expected value of the
    future after step `k` under those weights; for the Markov model `defense="decay"` (the
    cumulative target's own `V`, `delta_k = DECAY * r_k`). The constant
    `delta = DEFENSIVE * (K + 1)` of `defense="constant"` has more variance at `k = K` than
    either; the edge-by-edge samplers take none.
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
    eps: Any = eqx.field(converter=run_operand)  # () float64 threshold of frac_below_eps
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
    #: The block columns of all steps at once after the steps (`fused_blocks`), or, False, per
    #: step inside the engine's scan (tests compare the two).
    columns_after: bool = eqx.field(static=True, default=True)
    #: The nodes sampler's lane order (`proposals.node_layout`'s `perm`: the node held in each
    #: row of the state) where the states are held relabelled in it (`build`; then `x0`,
    #: `table`, `src` and `dst` are in lane order too), else None (the graph's labels).
    lanes: tuple | None = eqx.field(static=True, default=None)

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
        `default_defense`; `"terminal"` also weights the last step more in `V`:
        `proposal_tables`); `delta`: a constant `delta_k = delta` instead (then `defense` must
        be None).
        """

        prm = host_params(model, "the guided estimator")
        K = tables.steps
        chain = not getattr(tables, "exact", True)  # surrogate tables: the per-edge chains
        if sampler is None and not chain:
            sampler = dispatch.default_sampler(type(tables), prm.n, prm.num_edges)
        if tables.mode_dependent:
            sampler = "modes"
        if chain:
            sampler = "chain"
        if sampler not in dispatch.SAMPLERS:
            raise InputError(
                f"sampler must be one of {', '.join(dispatch.SAMPLERS)}, got {sampler!r}"
            )
        x0a = np.zeros(prm.n) if x0 is None else np.asarray(x0, np.float64)
        if delta is not None:
            if defense is not None:
                raise InputError("give the defensive term as delta or as defense, not both")
            dl, terms, name = float(delta), None, "constant"
            if not (np.isfinite(dl) and dl >= 0):
                raise InputError(f"delta must be a finite number >= 0, got {delta!r}")
        else:
            name = dispatch.default_defense(tables, sampler) if defense is None else defense
            steps_delta = dispatch.defense_terms(tables, name)
            if name in ("none", "constant"):  # one static constant: the program stays the same
                dl, terms = float(steps_delta[0]) if K else 0.0, None
            else:
                dl = dispatch.DECAY if name == "decay" else dispatch.TERMINAL_DECAY
                terms = steps_delta
        # the value function the proposal follows (`"terminal"`: the last step weighted more)
        ptab = tables if delta is not None else dispatch.proposal_tables(prm, tables, name)
        if chain:  # float32 table where the grouped proposal's products pay
            big = prm.n >= dispatch.GROUPED_MIN_NODES
            table, P, init = ptab.proposal_inputs(prm, sampler, GROUPED_TABLE_DTYPE if big
                                                  else np.float64)  # fmt: skip
        else:
            table, P, init = ptab.proposal_inputs(prm, sampler)
        src, dst = np.asarray(prm.src), np.asarray(prm.dst)
        perm = None
        if sampler == "nodes" and jnp.dtype(dtype).itemsize < 8 and prm.n:
            # the states held in the nodes sampler's lane order (by in-degree): the nodes
            # relabelled once here, so that its step reads `x`, `H` and writes `W_b x` without
            # a permutation (float32 states only: they take the proposal's own `W_b x`, no
            # `consensus_step` on the graph's labels)
            lay = proposals.node_layout(prm.n, src, dst)
            if lay.padded_nodes == prm.n:
                perm = lay.perm
                src, dst = lay.inv[src], lay.inv[dst]
                x0a = x0a[perm]
                table = np.asarray(table)[:, perm][:, :, perm]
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
            eps=float(eps),  # an operand: the field converts it (run_operand)
            dtype=jnp.dtype(dtype),
            src=tuple(int(v) for v in src),
            dst=tuple(int(v) for v in dst),
            lanes=None if perm is None else tuple(int(v) for v in perm),
            unroll_edges=len(prm.src) <= UNROLL_EDGES,
            unroll_nodes=model.graph.n <= CONSENSUS_UNROLL_NODES,
        )

    def num_steps(self) -> int:
        return self.steps

    def program_view(self) -> GuidedEstimator:
        # the tail's `m` and `keep` follow the path count and serve the host's accumulator only
        return dataclasses.replace(self, tail=(self.tail[0], 0, 0))

    @property
    def layout(self) -> str:
        """What ran, for the metadata and the checkpoint's fingerprint: the sampler, the dtype
        of the table it reads, the defensive constant and whether the states are held in the
        nodes sampler's lane order."""
        dt = np.dtype(self.table.dtype).name
        lanes = "" if self.lanes is None else ", nodes in lane order"
        if self.defense is None:
            return f"guided-{self.sampler} (table {dt}, delta {self.delta:g}{lanes})"
        lay = f"guided-{self.sampler} (table {dt}, delta {self.defense_name} {self.delta:g}"
        if self.defense_name == "terminal":
            lay += f", last step weight x{dispatch.TERMINAL:g}"
        return lay + lanes + ")"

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
            hi = 1 << max(0, (dispatch.NODES_TILE_ENTRIES // n).bit_length() - 1)
            return (BLOCK, max(BLOCK, min(8192, hi)))
        if self.sampler in ("grouped", "chain"):
            E = max(1, len(self.src))
            hi = 1 << max(0, (dispatch.GROUPED_TILE_ENTRIES // E).bit_length() - 1)
            return (BLOCK, max(BLOCK, min(8192, hi)))
        return (BLOCK, 8192)

    def _initial_states(self, ctx):
        n = self.x0.shape[0]
        t = ctx.index.shape[0]
        if self.x_init == "fixed":
            return jnp.broadcast_to(jnp.asarray(self.x0, self.dtype)[:, None], (n, t))
        w0, w1 = ctx.rng.node_words(ctx.key, ctx.index, n)
        u = open_uniform(w0, w1, self.dtype)
        if self.lanes is not None:  # node i's words, in its lane
            u = u[np.asarray(self.lanes)]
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
        xn = None
        if self.sampler == "nodes" and self.dtype.itemsize < 8:
            # the proposal's own `W_b x` (float64, rounded once to the state dtype: a node
            # copying a neighbour gets its value exactly, as in the exact-copy form) instead of a
            # second update; the bits only where the mode index is recorded
            words, rng_state = ctx.rng.word_array(rng_state, ctx.key, ctx.index, k, E)
            b, lr, _, xn = proposals.iid_nodes_step(
                x, tab, s, self.q, self.a, np.array(self.src), np.array(self.dst), words,
                delta=dl, gemm_dtype=tab.dtype, bits=E <= 30,
            )  # fmt: skip
            xn = xn.astype(x.dtype)
            if E <= 30:
                mode = sum(b[e].astype(jnp.int32) << (E - 1 - e) for e in range(E))
        elif self.sampler in ("edges", "grouped", "nodes", "chain"):
            words, rng_state = ctx.rng.word_array(rng_state, ctx.key, ctx.index, k, E)
            # computed once, read by every edge's draw (else XLA copies the generator's rounds
            # into each consumer's kernel: a larger program, slower to compile)
            words = jax.lax.optimization_barrier(words)
            q = self.q
            if self.sampler == "chain":  # Markov edges given the current ones, a surrogate value
                P = jnp.asarray(self.P, jnp.float64)
                nxt = jnp.where(mode, P[:, 1, 1][:, None], P[:, 0, 1][:, None])  # P(on | now)
                q = jnp.where(k == 0, jnp.asarray(self.init_modes, jnp.float64)[:, None], nxt)
            b, lr = dispatch.draw_iid(self.sampler, x, tab, s, q, self.a, self.src, self.dst,
                                      words, delta=dl, unroll=self.unroll_edges)  # fmt: skip
            if self.sampler == "chain":  # the current edge states
                mode = b
            elif E <= 30:  # the mode index, recorded for `run_tile` (edge 0 most significant)
                mode = sum(b[e].astype(jnp.int32) << (E - 1 - e) for e in range(E))
        else:
            words, rng_state = ctx.rng.words(rng_state, ctx.key, ctx.index, k, 1)
            # Markov: the prior of a mode given the previous one (the initial law at step 0);
            # i.i.d.: the law P(t) at every step
            dep = self.mode_dependent
            mode, lr, _ = markov_modes_step(x, tab, mode if dep else None, self.P, self.init_modes,
                                            words[0], first=(k == 0) if dep else None,
                                            delta=dl)  # fmt: skip
            b = mode_bits(mode, E)
        logw = logw + jnp.where(ctx.valid, lr, 0.0)
        if xn is None:
            xn = consensus_step(self.graph, x, b, s.astype(x.dtype), unroll=self.unroll_nodes)
        return (xn, logw, mode, rng_state), (step_values(xn, ctx.valid), logw)

    def fused_blocks(self, ctx):
        """The tile's block columns (`AbstractEstimator.fused_blocks`): the steps' compact
        observations `(X, ||d||^2, log L)` are stacked, shape `(K + 1, T)` each, and the
        columns (`weighted_columns`) and their block trees (`block_partials`, `join_lanes`,
        `lane_maxima`) are evaluated once over all the steps instead of inside the step loop,
        from one set of kernels instead of two (the engine reduces step 0's observation outside
        its loop, and the loop body holds the columns again). Elementwise operations and the
        same fixed trees on the same values: the bits of the engine's scan (tests compare
        them). (Keeping the `(K + 1, N, T)` states to take their values after the steps too made
        the program smaller still, but not measurably faster to compile, and the run slower;
        XLA then also fuses, and contracts multiply-adds, differently from the scan.)"""
        if not self.columns_after:
            return None
        state, obs0 = self.init(ctx)
        if self.steps:

            def body(state, inp):
                k, xs_k = inp
                return self.step(ctx, state, k, xs_k)

            ks = jnp.arange(self.steps, dtype=jnp.uint32)
            _, obs = jax.lax.scan(body, state, (ks, self.inputs()))
            obs = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), obs0, obs)
        else:
            obs = jax.tree_util.tree_map(lambda a: a[None], obs0)
        vals = self.observe(ctx, obs)  # (K + 1, T) each
        bcols, tcols = split_columns(self)
        ops = tuple(c.op for c in bcols)
        groups = tuple(
            (op, tuple(c for c in range(len(ops)) if ops[c] == op)) for op in dict.fromkeys(ops)
        )
        stacked = tuple(jnp.stack([vals[bcols[c].name] for c in cols]) for _, cols in groups)
        parts = block_partials(stacked, tuple(op for op, _ in groups), BLOCK)
        out = jnp.concatenate(join_lanes(parts, tuple(op for op, _ in groups)))  # (C, K+1, nb)
        order = [c for _, cols in groups for c in cols]
        if order != sorted(order):
            out = out[np.argsort(order)]
        if not tcols:
            return out
        lanes = tail_lanes(self)
        return out, jnp.stack([lane_maxima(vals[c.name], lanes, BLOCK) for c in tcols])

    def xla_options(self) -> dict:
        return guided_compiler_options()

    def accumulator(self):
        return GuidedMoments(self.steps, tail_keep=int(self.tail[2]))

    def accumulator_from_arrays(self, d):
        return GuidedMoments.from_arrays(d)
