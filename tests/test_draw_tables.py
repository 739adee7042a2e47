"""Draw tables: the thresholds of the edge draws, computed once on the host and handed to the
compiled programs. The host tables are the traced ones bit for bit, their layout is the
documented one, the draws from them are the models' own draws bit for bit (both layouts, every
group size, shorter last groups, sure and impossible edges), and a run with them is the run
without them."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from node_failure_model import NodeFailureModel

import jaxcons as jc
from jaxcons import _simulate as S
from jaxcons._engine import make_plan, run
from jaxcons._network.base import pack_bits
from jaxcons._network.draw_tables import TableDraws

P4 = jc.paper4()
T = 64


def _chain(e):
    return jc.Graph.from_edges([(i, i + 1) for i in range(e)], n=e + 1)


def _words(rng, g, t=T):
    w = rng.integers(0, 2**32, size=(g, t), dtype=np.uint64).astype(np.uint32)
    w[:, 0] = 0  # the extreme words: below every threshold / past every threshold
    w[:, 1] = 0xFFFFFFFF
    return w


def _random_models(rng, e):
    """IID models of every group size and Markov models of both (started on, off and
    stationary: sure, impossible and random initial modes), with random, sure (q = 1) and
    simple probabilities."""
    g = _chain(e)
    q = rng.choice([rng.uniform(0.01, 0.99), 1.0, 0.5, 1 / 3], size=e)
    q = np.where(rng.uniform(size=e) < 0.5, rng.uniform(1e-4, 1.0, size=e), q)
    models = [jc.IIDModel(g, q, draw_group=grp) for grp in (1, 2, 4)]
    p = rng.uniform(0.05, 0.95, size=e)
    for grp, init in ((1, "on"), (2, "stationary"), (2, "off")):
        qm = rng.uniform(0.05, 0.95, size=e)
        models.append(jc.MarkovModel(g, p, qm, init=init, draw_group=grp))
    return models


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_host_tables_are_the_traced_tables(seed):
    """NumPy on the host and `jnp` inside a program: the same float64 operations in the same
    order, the same uint32 thresholds."""
    rng = np.random.default_rng(seed)
    models = _random_models(rng, int(rng.integers(1, 12)))
    with jax.enable_x64(True):  # one compiled program for all of them
        refs = jax.jit(lambda ms: [m.draw_tables(traced=True) for m in ms])(models)
    for m, ref in zip(models, refs, strict=True):
        for a, b in zip(ref, m.draw_tables(), strict=True):
            a = np.asarray(a)
            assert a.dtype == b.dtype == np.uint32 and a.shape == b.shape, m
            np.testing.assert_array_equal(a, b, err_msg=repr(m))


def test_table_layout():
    """One-edge groups hold (threshold, always); larger groups their cumulative thresholds,
    padded with 2^32 - 1, then the cap; chains one row per previous group mode, and their
    initial law in one row."""
    t1, n1 = jc.IIDModel(P4, [0.25, 1.0, 0.5, 0.5], draw_group=1).draw_tables()
    t2, _ = jc.IIDModel(jc.cycle(3), 0.5, draw_group=2).draw_tables()
    t0, tm = jc.MarkovModel(P4, 0.5, 0.25, draw_group=2, init="off").draw_tables()
    assert t1.shape == (4, 1, 2)
    np.testing.assert_array_equal(t1[:, 0], [[2**30, 0], [0, 1], [2**31, 0], [2**31, 0]])
    np.testing.assert_array_equal(n1, t1)  # i.i.d.: the same law at every step
    assert t2.shape == (2, 1, 4)
    np.testing.assert_array_equal(t2[0, 0], [2**30, 2**31, 3 * 2**30, 3])
    np.testing.assert_array_equal(t2[1, 0], [2**31, 2**32 - 1, 2**32 - 1, 1])
    assert tm.shape == (2, 4, 4)
    # previous pair mode 0 (both off): each edge on with q = 0.25
    np.testing.assert_array_equal(tm[0, 0], [9 * 2**28, 12 * 2**28, 15 * 2**28, 3])
    # previous mode 3 (both on): each on with 1 - p = 0.5
    np.testing.assert_array_equal(tm[0, 3], [2**30, 2**31, 3 * 2**30, 3])
    # started off: mode 0 surely, so every threshold is at the top and the cap is mode 0
    assert t0.shape == (2, 1, 4)
    np.testing.assert_array_equal(t0[0, 0], [2**32 - 1, 2**32 - 1, 2**32 - 1, 0])
    # a model that draws without tables says so (the engine then calls its own draws)
    assert NodeFailureModel(P4, 0.2).draw_tables() is None


@pytest.mark.float64
@pytest.mark.parametrize(("num_edges", "rows"), [(3, "model"), (40, "arrays"), (70, "none")])
def test_draws_from_host_tables_are_the_models_draws(num_edges, rows):
    """`TableDraws` (the host tables) against the models' own draws, which compute their
    thresholds from the probabilities: the same packed states for `b(0)` and for `b(k + 1)`
    given random previous states, in the array layout; in the written-out layout against the
    model's written-out draws (3 edges: shorter last groups) or, on two carry words (40
    edges), against the table's array draws (the models' written-out draws compile in time
    growing with the edges; they equal their array draws: tests/test_arrays_layout.py)."""
    rng = np.random.default_rng(num_edges)
    models = _random_models(rng, num_edges)
    tables = [m.draw_tables() for m in models]  # host arrays: constants of the program

    @jax.jit  # all in one program
    def both(ms, w0, w1, prev_bits):
        out = []
        for m, t, a, b, pb in zip(ms, tables, w0, w1, prev_bits, strict=True):
            d = TableDraws(m, t)
            prev = pack_bits(list(pb))
            first, nxt = d.draw_initial_array(a), d.draw_next_array(b, jnp.stack(prev))
            pairs = [
                (first, m.draw_initial_array(a)),
                (nxt, m.draw_next_array(b, jnp.stack(prev))),
            ]
            if rows != "none":
                ra, rb = _unstack(a), _unstack(b)
                got0, got1 = jnp.stack(d.draw_initial(ra)), jnp.stack(d.draw_next(rb, prev))
                if rows == "model":
                    ref0, ref1 = jnp.stack(m.draw_initial(ra)), jnp.stack(m.draw_next(rb, prev))
                else:
                    ref0, ref1 = first, nxt
                pairs += [(got0, ref0), (got1, ref1)]
            out.append(pairs)
        return out

    w0 = [_words(rng, m.words_per_step) for m in models]
    w1 = [_words(rng, m.words_per_step) for m in models]
    prev = [rng.random((num_edges, T)) < 0.5 for _ in models]
    res = both(models, w0, w1, prev)
    for m, pairs in zip(models, res, strict=True):
        for got, ref in pairs:
            np.testing.assert_array_equal(np.asarray(got), np.asarray(ref), err_msg=repr(m))


def _unstack(w):
    return tuple(w[i] for i in range(w.shape[0]))


def _run(model, layout, *, tables, estimator="plain", kernel="xla"):
    x0 = np.linspace(-1.0, 2.0, model.graph.n)
    a = S._check_args(
        model, 0.2, x0, paths=1500, steps=9, seed=4, estimator="plain", exact="off",
        x_init="fixed", chunk_size=None, dtype=jnp.float32, eps=1e-3, keep_paths=0,
        checkpoint=None, rng="threefry2x32-20", on_chunk=None, kernel=kernel,
    )  # fmt: skip
    est, _, _, a = S._make_estimator(model, a)
    assert est.tables is not None  # simulate hands the program the host tables
    est = dataclasses.replace(est, layout=layout, tables=est.tables if tables else None)
    plan = make_plan(est, a.paths, None, a.chunk_size)
    return run(est, plan, a.key_words, a.rng).result.arrays()


@pytest.mark.parametrize("layout", ["rows", "arrays"])
def test_a_run_with_host_tables_is_the_run_without_them(layout):
    """The engine's program with the host tables and with the thresholds computed inside it:
    the same statistics, bit for bit (a chain of pairs and its shorter last group)."""
    m = jc.MarkovModel(jc.cycle(5), [0.2, 0.5, 0.7, 0.9, 0.1], 0.4, init="on")
    a = _run(m, layout, tables=True)
    b = _run(m, layout, tables=False)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_lyapunov_runs_draw_from_host_tables(monkeypatch):
    """The Lyapunov estimator too: with the host tables and with the thresholds computed inside
    the program (a model without tables), the same exponent, bit for bit."""
    m = jc.MarkovModel(P4, 0.6, 0.9)
    kw = dict(paths=128, steps=30, burn_in=5, seed=2)
    with_tables = jc.lyapunov_exponent(m, 0.4, **kw)
    monkeypatch.setattr(jc.MarkovModel, "draw_tables", lambda self, traced=False: None)
    no_tables = jc.lyapunov_exponent(m, 0.4, **kw)
    assert with_tables.lyapunov == no_tables.lyapunov and with_tables.se == no_tables.se
