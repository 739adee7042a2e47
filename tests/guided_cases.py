"""Cases shared by the guided-proposal tests: small graphs, one step's inputs, the statistics
whose weighted sums must be exact, the enumeration of every edge sequence of a few i.i.d. steps,
and runs through `simulate` (one process, and two host devices in a subprocess)."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import edge_laplacians_np

import jaxcons as jc
from jaxcons._estimators import guided_dispatch as D
from jaxcons._estimators.tables import guided_tables

# 6 nodes, 11 edges, in-degrees 0..4 (node 0 has none): blocks, nodes without edges, nodes
# with several edges
G6 = jc.Graph(
    6,
    [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 1), (0, 3), (4, 1), (2, 5), (1, 3), (4, 3)],
    weights=[1.0, 0.7, 1.3, 0.9, 1.1, 0.8, 1.2, 0.6, 1.0, 1.4, 0.5],
)
TRI = jc.Graph(3, [(0, 1), (1, 2), (2, 0), (0, 2)], weights=[1.0, 0.7, 1.3, 0.9])


def all_modes(E: int) -> np.ndarray:
    """Every edge subset of `E` edges, shape `(2^E, E)` 0/1 (edge 0 the most significant)."""
    return np.array(list(itertools.product([0, 1], repeat=E)), dtype=np.int64)


def W(graph, mode, s):
    """The dense update `I - s L(mode)`."""
    return np.eye(graph.n) - s * np.tensordot(mode, edge_laplacians_np(graph), 1)


def step_inputs(seed=1, cols=3):
    """`(q, H, x)` of one step on `G6`: on-probabilities, `H_1` of a two-step table, states."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(0.15, 0.85, size=G6.num_edges)
    H = guided_tables(jc.IIDModel(G6, q), 0.6, 2, x0=rng.normal(size=6)).H[1]
    return q, H, rng.normal(size=(6, cols))


def statistics(x) -> dict:
    """The per-path statistics the guided estimator weights, from states `x` `(N, S)`."""
    d = x - x.mean(0)
    X = x.max(0) - x.min(0)
    return {"d2": (d * d).sum(0), "X": X, "X2": X * X, "above": (X > 1e-6) * 1.0}


def quantised_draw(q_e: float, g0: float, g1: float, word: int) -> tuple[int, float]:
    """The reference of one guided edge draw: the proposal's on-probability from the
    conditional values `g0`, `g1` (edge off / on), quantised to the 32-bit threshold the
    kernels compare the word with. Returns `(on, log P(b_e) - log Q(b_e))`."""
    p1 = q_e * g1 / (q_e * g1 + (1 - q_e) * g0)
    thr = np.floor(p1 * 2.0**32)
    on = int(word < thr)
    qhat = thr / 2.0**32 if on else 1 - thr / 2.0**32
    return on, float(np.log(q_e if on else 1 - q_e) - np.log(qhat))


def check_iid_exactly_unbiased(graph, q, tab, x0, step):
    """Every edge sequence of `tab.steps` i.i.d. steps from `x0`: the proposal's law sums to 1,
    `Q L = P` sequence by sequence, `sum Q L f(x_k) = sum P f(x_k)` for every statistic and
    `sum Q L ||d(k)||^2 = m_k` (the exact recursion).

    `step(k, x, forced)` evaluates the proposal of step `k` at the states `x` `(N, S)` and the
    forced bits `(E, S)`: it returns `(log_ratio (S,), x_next or None)`; a returned `x_next` is
    checked against the dense update. Every call gets `M^K` columns (`M = 2^E`; the sequences
    so far repeated), so that a `step` compiled with step `k`'s table and step size as
    arguments (op by op, each of its operations would compile on its own) is one program for
    every step and every case of the same graph.
    """
    E = graph.num_edges
    mm = all_modes(E)
    M = mm.shape[0]
    width = M**tab.steps
    x = x0[:, None]
    Pp, Qp, Lk = np.ones(1), np.ones(1), np.ones(1)
    with jax.enable_x64(True):
        for k in range(tab.steps + 1):
            f = statistics(x)
            assert Qp.sum() == pytest.approx(1.0, rel=1e-12)
            np.testing.assert_allclose(Qp * Lk, Pp, rtol=1e-10, atol=1e-300)
            for name, v in f.items():
                assert np.sum(Qp * Lk * v) == pytest.approx(np.sum(Pp * v), rel=1e-10), name
            assert np.sum(Qp * Lk * f["d2"]) == pytest.approx(tab.m[k], rel=1e-10)
            if k == tab.steps:
                break
            xr = np.repeat(x, M, axis=1)
            tr = np.tile(np.arange(M), x.shape[1])
            s = tab.step_sizes[k]
            cols = np.arange(width) % tr.size  # padding: the real columns first
            lr, xn = step(k, xr[:, cols], jnp.asarray(mm[tr[cols]].T.astype(bool)))
            lr = np.asarray(lr)[: tr.size]
            xn = None if xn is None else np.asarray(xn)[:, : tr.size]
            pstep = np.prod(np.where(mm[tr] == 1, q, 1 - q), 1)
            x = np.stack([W(graph, mm[t], s) @ xr[:, c] for c, t in enumerate(tr)], 1)
            if xn is not None:
                np.testing.assert_allclose(np.asarray(xn), x, rtol=1e-12, atol=1e-12)
            Pp = np.repeat(Pp, M) * pstep
            Qp = np.repeat(Qp, M) * pstep * np.exp(-lr)
            Lk = np.repeat(Lk, M) * np.exp(lr)


def er20():
    """A random directed graph of 20 nodes (in-degrees 0 to several)."""
    rng = np.random.default_rng(11)
    edges = [(j, i) for i in range(20) for j in range(20) if i != j and rng.random() < 0.12]
    return jc.Graph(20, edges)


#: The run of the simulate tests on `er20` (`paths` over several tiles of 1024).
SIM = dict(paths=3000, steps=25, seed=3, progress=False, estimator="guided")


def sim(model, **kw):
    return jc.simulate(model, 0.25, np.arange(20.0), **dict(SIM, **kw))


def small_tiles(monkeypatch, model):
    """Tiles of 1024 paths for the by-destination samplers on `model` (their bounds scale with
    the edges, the nodes): `sim`'s 3000 paths then fill three tiles."""
    monkeypatch.setattr(D, "GROUPED_TILE_ENTRIES", 1024 * model.graph.num_edges)
    monkeypatch.setattr(D, "NODES_TILE_ENTRIES", 1024 * model.graph.n)


def two_device_runs(samplers) -> dict:
    """The `er20` run of `sim` with each of `samplers` and `small_tiles` on 2 host devices (one
    subprocess for all; the three tiles shared two and one): `{sampler: (mean_d2, se_d2,
    devices, layout)}`."""
    code = (
        "import json, numpy as np, jaxcons as jc\n"
        "from jaxcons._estimators import guided_dispatch as D\n"
        "rng = np.random.default_rng(11)\n"
        "edges = [(j, i) for i in range(20) for j in range(20) if i != j and rng.random() < 0.12]\n"
        "m = jc.IIDModel(jc.Graph(20, edges), 0.7)\n"
        "D.GROUPED_TILE_ENTRIES = 1024 * m.graph.num_edges\n"
        "D.NODES_TILE_ENTRIES = 1024 * m.graph.n\n"
        "out = {}\n"
        f"for sampler in {list(samplers)!r}:\n"
        "    D.default_sampler = lambda *a, s=sampler: s\n"
        f"    r = jc.simulate(m, 0.25, np.arange(20.0), **{SIM!r})\n"
        "    out[sampler] = [r.mean_d2.tolist(), r.se_d2.tolist(), r.metadata['devices'],"
        " r.metadata['layout']]\n"
        "print(json.dumps(out))\n"
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=300)  # fmt: skip
    return {k: tuple(v) for k, v in json.loads(out.stdout.strip().splitlines()[-1]).items()}
