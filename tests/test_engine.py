"""The path engine: invariances (chunk size, tile size, devices, resume) tested once, for a
trivial estimator and for the plain and Lyapunov estimators; a third network model in one file."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from node_failure_model import NodeFailureModel

import jaxcons as jc
from jaxcons._engine import Threefry, make_plan, run
from jaxcons._engine import core as engine_core
from jaxcons._estimators.base import BLOCK, AbstractAccumulator, AbstractEstimator, Column

KEY = np.array([7, 11], np.uint32)


class Sums(AbstractAccumulator):
    """Plain float64 sums of the block columns, merged in block order."""

    def __init__(self, steps, cols=None, paths_done=0, blocks_done=0):
        self.cols = cols if cols is not None else {}
        self.steps = steps
        self.paths_done, self.blocks_done = paths_done, blocks_done

    def merge(self, blocks, valid):
        for k, v in blocks.items():
            self.cols[k] = np.concatenate([self.cols.get(k, np.zeros((self.steps + 1, 0))), v], 1)
        self.paths_done += int(valid.sum())
        self.blocks_done += len(valid)

    def arrays(self):
        out = {f"c_{k}": v for k, v in self.cols.items()}
        out["counters"] = np.array([self.steps, self.paths_done, self.blocks_done])
        return out

    @classmethod
    def from_arrays(cls, d):
        c = np.asarray(d["counters"])
        cols = {k[2:]: np.array(d[k]) for k in d if k.startswith("c_")}
        return cls(int(c[0]), cols, int(c[1]), int(c[2]))


class Walk(AbstractEstimator):
    """A test estimator: `a(k+1) = a(k) + u_k (1 + x_k)` from the generator's first word per
    step (`u_k` in [0, 1) with 24 bits), with per-block sums / maxima, or the final `a` and the
    number of `end_period` calls per path."""

    output: ClassVar[str] = "blocks"
    steps: int = eqx.field(static=True)
    seg: tuple = eqx.field(static=True, default=())
    lo: int = eqx.field(static=True, default=BLOCK)
    hi: int = eqx.field(static=True, default=8192)

    def num_steps(self):
        return self.steps

    def segments(self):
        return self.seg or super().segments()

    def inputs(self):
        return jnp.arange(self.steps, dtype=jnp.float64) * 0.25

    def tile_bounds(self):
        return (self.lo, self.hi)

    def columns(self):
        return (Column("count", "sum"), Column("sum_a", "sum"), Column("max_a", "max"))

    def init(self, ctx):
        a = jnp.zeros(ctx.index.shape, jnp.float64)
        return (a, jnp.zeros(ctx.index.shape, jnp.int32), ctx.rng.init(ctx.key, ctx.index)), a

    def step(self, ctx, state, k, x_k):
        a, periods, rs = state
        (w, _), rs = ctx.rng.words(rs, ctx.key, ctx.index, k, 2)
        a = a + (w >> jnp.uint32(8)).astype(jnp.float64) * 2.0**-24 * (1.0 + x_k)
        return (a, periods, rs), a

    def observe(self, ctx, a):
        v = ctx.valid
        return {"count": jnp.where(v, 1.0, 0.0), "sum_a": jnp.where(v, a, 0.0), "max_a": a * v}

    def end_period(self, ctx, state):
        a, periods, rs = state
        return a, periods + 1, rs

    def accumulator(self):
        return Sums(self.steps)

    def accumulator_from_arrays(self, d):
        return Sums.from_arrays(d)


class WalkPaths(Walk):
    output: ClassVar[str] = "paths"

    def step(self, ctx, state, k, x_k):
        return super().step(ctx, state, k, x_k)[0], None

    def init(self, ctx):
        return super().init(ctx)[0], None

    def final(self, ctx, state):
        return state[0], state[1][None]


def walk_reference(paths, steps):
    """`a(k)` of every path, shape `(steps + 1, paths)`, straight from the generator."""
    idx = jnp.arange(paths, dtype=jnp.uint32)
    a = np.zeros((steps + 1, paths))
    # one compiled program for every step (op by op, each operation would compile on its own)
    first_word = jax.jit(lambda k: Threefry().words((), KEY, idx, k, 1)[0][0])
    with jax.enable_x64(True):
        for k in range(steps):
            w = np.asarray(first_word(np.uint32(k)))
            a[k + 1] = a[k] + (w >> 8).astype(np.float64) * 2.0**-24 * (1.0 + 0.25 * k)
    return a


def _walk(est, paths, chunk=None, **kw):
    plan = make_plan(est, paths, jax.devices()[:1], chunk)
    return run(est, plan, KEY, Threefry(), **kw)


def test_walk_blocks_match_the_generator_and_ignore_batching():
    paths, steps = 2600, 5
    ref = walk_reference(paths, steps)
    outs = [
        _walk(Walk(steps), paths),
        _walk(Walk(steps, lo=BLOCK, hi=BLOCK), paths, chunk=BLOCK),  # one block per chunk
        _walk(Walk(steps, lo=2048, hi=2048), paths, chunk=700),  # chunk rounded up to a tile
    ]
    base = outs[0].result.cols
    nb = -(-paths // BLOCK)
    assert base["count"].shape == (steps + 1, nb)
    np.testing.assert_array_equal(base["count"].sum(1), paths)
    for b in range(nb):
        sl = slice(b * BLOCK, min(paths, (b + 1) * BLOCK))
        np.testing.assert_allclose(base["sum_a"][:, b], ref[:, sl].sum(1), rtol=1e-13)
        np.testing.assert_array_equal(base["max_a"][:, b], ref[:, sl].max(1))
    assert [o.chunks_run for o in outs] == [1, nb, 2]
    for o in outs[1:]:
        for k in base:
            np.testing.assert_array_equal(o.result.cols[k], base[k])


@pytest.mark.parametrize("seg", [((7, 0),), ((3, 2), (4, 3)), ((0, 0), (7, 7))])
def test_paths_output_and_segments(seg):
    """Per-path outputs come back in path order; `end_period` runs after every `period` steps
    of a segment and after its last one."""
    paths = 333
    ref = walk_reference(paths, 7)[-1]
    calls = sum(0 if p <= 0 else -(-n // p) for n, p in seg)
    outs = [_walk(WalkPaths(7, seg, lo=64, hi=128), paths, chunk=c) for c in (None, 64, 1000)]
    for o in outs:
        a, periods = o.result
        assert a.shape == (paths,) and periods.shape == (1, paths)
        np.testing.assert_allclose(a, ref, rtol=1e-14)
        np.testing.assert_array_equal(a, outs[0].result[0])
        assert np.all(periods == calls)


def test_resume_runs_only_the_missing_chunks(tmp_path):
    est, paths, ck = Walk(4, lo=BLOCK, hi=BLOCK), 5 * BLOCK - 100, tmp_path / "walk.ckpt"
    full = _walk(est, paths, chunk=BLOCK)
    seen = []

    def stop(done, total):
        seen.append(done)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _walk(est, paths, chunk=BLOCK, checkpoint=ck, fingerprint={"t": 1}, on_chunk=stop)
    again = _walk(est, paths, chunk=2 * BLOCK, checkpoint=ck, fingerprint={"t": 1})
    assert seen == [BLOCK, 2 * BLOCK] and again.chunks_run == 2  # 3 blocks left, 2 per chunk
    for k, v in full.result.cols.items():
        np.testing.assert_array_equal(again.result.cols[k], v)
    done = _walk(est, paths, checkpoint=ck, fingerprint={"t": 1})
    assert done.chunks_run == 0
    with pytest.raises(jc.CheckpointError, match="different parameters"):
        _walk(est, paths, checkpoint=ck, fingerprint={"t": 2})


def test_default_chunk_follows_the_work():
    from jaxcons._simulate import CHUNK_MAX, CHUNK_WORK, default_chunk

    small = jc.IIDModel(jc.paper4(), 0.5)
    assert default_chunk(50, small) == CHUNK_MAX  # short horizon, small graph: the path cap
    big = jc.IIDModel(jc.cycle(32), 0.5)
    assert default_chunk(10**4, big) == CHUNK_WORK // (10**4 * 64)  # long horizon: the work cap
    assert default_chunk(10**9, big) == 1


@pytest.mark.parametrize(
    "paths,ndev,chunk",
    [(2600, 1, 1024), (10**6, 2, 1 << 18), (3000, 4, None), (513, 2, None), (9000, 3, 4096)],
)
def test_device_shares_cover_the_paths_with_whole_even_tiles(paths, ndev, chunk):
    """Every chunk but the last is full; each device's share is a contiguous run of whole tiles,
    the shares differ by at most one tile, they tile the chunk in order, and only the last
    share of the run holds padding, less than one tile in the whole run."""
    from jaxcons._engine.core import Plan, shares

    def ceil(a, b):
        return -(-a // b)

    tile = 512
    per_dev = ceil(ceil(chunk or paths, ndev), tile) * tile
    plan = Plan(paths, tuple(range(ndev)), tile, per_dev)
    first, covered, run_tiles = 0, 0, 0
    while first < paths:
        starts, counts, valid = shares(plan, first)
        assert counts.max() - counts.min() <= 1 and counts.max() <= per_dev // tile
        assert np.array_equal(starts, first + tile * np.concatenate([[0], np.cumsum(counts)[:-1]]))
        assert valid.sum() == min(plan.chunk, paths - first)
        if first + plan.chunk < paths:
            assert counts.sum() * tile == plan.chunk  # a full chunk
        run_tiles += int(counts.sum())
        covered += int(valid.sum())
        first += plan.chunk
    assert covered == paths
    assert (
        run_tiles * tile - paths < tile
    )  # the whole run's padding is less than one tile  # padding: less than one tile in all


def test_chunk_size_is_capped_at_the_paths():
    plan = make_plan(Walk(3), 2000, jax.devices()[:1], 10**12)
    assert plan.chunk == 2048 and plan.tile == 2048
    plan = make_plan(Walk(3), 2000, jax.devices()[:1])
    assert plan.chunk == 2048


def test_lyapunov_chunk_and_tile_invariance():
    m = jc.MarkovModel(jc.paper4(), p=0.3, q=0.6)
    kw = dict(paths=2500, steps=40, burn_in=7, renorm_every=5, seed=3, devices=jax.devices()[:1])
    # tiles of 1024 paths: one chunk of 3 tiles, then chunks of 2 tiles, the last of which
    # runs one tile (each chunk size is a program of its own)
    a = jc.lyapunov_scan(m, [0.6, 1.3], **kw)
    c = jc.lyapunov_scan(m, [0.6, 1.3], chunk_size=1100, **kw)
    assert (a.results[0].chunk_size, c.results[0].chunk_size) == (3072, 2048)
    for x, y in zip(a.results, c.results, strict=True):
        np.testing.assert_array_equal(x.per_path, y.per_path)
        np.testing.assert_array_equal(x.consensus_steps, y.consensus_steps)


def test_device_count_invariance_all_estimators():
    """1 and 3 host devices (uneven shares of the tiles): the test estimator, plain statistics and
    Lyapunov, bitwise."""
    code = textwrap.dedent(
        """
        import sys
        sys.path.insert(0, TESTS_DIR)
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np, jaxcons as jc
        from test_engine import Walk, WalkPaths, _walk, KEY
        from jaxcons._engine import Threefry, make_plan, run
        assert len(jax.devices()) == 3
        m = jc.MarkovModel(jc.paper4(), p=0.3, q=0.6)
        out = {}
        for d in (1, 3):
            dev = jax.devices()[:d]
            r = jc.simulate(m, 0.9, [5, 2, 1, 1], paths=3000, steps=4, seed=4, progress=False,
                            devices=dev, estimator="plain")
            lam = jc.lyapunov_scan(m, [0.7, 1.2], paths=200, steps=30, burn_in=4, devices=dev)
            wp = run(WalkPaths(3, ((3, 2),), 64, 128), make_plan(WalkPaths(3), 300, dev),
                     KEY, Threefry()).result
            # tiles of two blocks; a full chunk of 3072 and a last one of 1100 paths: tile
            # shares [1, 1, 0] on 3, the last tile's second block padding only
            two = Walk(3, lo=1024, hi=1024)
            ws = run(two, make_plan(two, 4172, dev, 3072), KEY, Threefry())
            assert ws.chunks_run == 2
            out[d] = ([getattr(r, k) for k in jc.SimulationResult.SERIES]
                      + [x.per_path for x in lam.results] + list(wp)
                      + list(ws.result.cols.values()))
        for d in (3,):
            for x, y in zip(out[1], out[d], strict=True):
                assert np.array_equal(x, y, equal_nan=True)
        print("OK")
    """
    ).replace("TESTS_DIR", repr(os.path.dirname(__file__)))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=3")
    env.pop("JAX_NUM_CPU_DEVICES", None)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=400, env=env
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "OK" in out.stdout


# ------------------------------------------------------------------------- a third model
def exact_d2_node_failure(graph, r, tau, x0, steps):
    """E||d(k)||^2 by enumerating the 2^n node states: S <- sum_s P(s) J W_s S W_s' J."""
    n = graph.n
    j = np.eye(n) - np.ones((n, n)) / n
    ws, ps = [], []
    for s in range(1 << n):
        down = (s >> np.arange(n)) & 1 == 1
        lap = np.zeros((n, n))
        for a, (src, dst) in zip(np.asarray(graph.weights), graph.edges, strict=True):
            if not down[dst]:
                lap[dst, dst] += a
                lap[dst, src] -= a
        ws.append(j @ (np.eye(n) - tau * lap))
        ps.append(np.prod(np.where(down, r, 1 - r)))
    d = j @ np.asarray(x0, np.float64)
    s_mat = np.outer(d, d)
    out = [np.trace(s_mat)]
    for _ in range(steps):
        s_mat = sum(p * w @ s_mat @ w.T for p, w in zip(ps, ws, strict=True))
        out.append(np.trace(s_mat))
    return np.array(out)


def test_node_failure_model_matches_enumeration():
    g = jc.Graph(3, [(0, 1), (1, 2), (2, 0), (0, 2)], [1.0, 0.5, 2.0, 1.0])
    r = np.array([0.3, 0.1, 0.5])
    model = NodeFailureModel(g, r)
    x0 = [3.0, 0.0, -1.0]
    exact = exact_d2_node_failure(g, r, 0.4, x0, 12)
    res = jc.simulate(
        model, 0.4, x0, paths=60_000, steps=12, seed=5, progress=False, estimator="plain",
        exact="off",
    )  # fmt: skip
    z = (res.mean_d2[1:] - exact[1:]) / res.se_d2[1:]
    assert np.all(np.abs(z) < 4), z
    assert res.metadata["model"]["kind"] == "node-failure"
    # the mode law over edge states: node 2 down turns edges 1 and 3 off together
    probs = model.initial_mode_probs()
    assert probs.sum() == pytest.approx(1.0)
    both_off = [m for m, b in enumerate(model.modes()) if not b[1] and not b[3]]
    assert probs[both_off].sum() == pytest.approx(0.5)


COLUMNS_RUN = dict(paths=3000, steps=12, seed=4, progress=False, estimator="plain", kernel="xla")


@pytest.fixture(scope="module")
def columns_apart():
    """The plain statistics with each column reduced on its own, in the declared order: the
    reference of both column orders (the statistics are named, whatever the columns' order)."""
    engine_core._runner.cache_clear()  # no program traced under another test's patch
    return jc.simulate(jc.IIDModel(jc.paper4(), 0.5), 1.1, [5.0, 2.0, 1.0, 1.0], **COLUMNS_RUN)


@pytest.mark.parametrize("order", ["as-declared", "ops-interleaved"])
def test_columns_reduced_stacked_equal_columns_reduced_apart(monkeypatch, order, columns_apart):
    """`stack_columns`: the columns of one op reduced as one stacked array give each column's
    own tree, so the statistics equal those reduced column by column (to the rounding of XLA's
    multiply-add contraction, which the stacked program may place differently), also when the
    columns of an op are not next to each other."""
    from jaxcons._estimators.plain import DEVICE_COLUMNS, PlainEstimator

    cols = [Column(n, op) for n, op in DEVICE_COLUMNS]
    if order == "ops-interleaved":  # max, sums, max, sums
        maxes = [c for c in cols if c.op == "max"]
        sums = [c for c in cols if c.op == "sum"]
        cols = [maxes[0], *sums[:3], maxes[1], *sums[3:]]
        monkeypatch.setattr(PlainEstimator, "columns", lambda self: tuple(cols))
    model = jc.IIDModel(jc.paper4(), 0.5)
    apart = columns_apart
    # the patched class attributes are read while tracing: the engine's programs are built anew
    # (the rest of JAX's caches, which later tests use, are kept)
    monkeypatch.setattr(PlainEstimator, "stack_columns", True)
    engine_core._runner.cache_clear()
    stacked = jc.simulate(model, 1.1, [5.0, 2.0, 1.0, 1.0], **COLUMNS_RUN)
    for name in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "max_X2"):
        np.testing.assert_allclose(getattr(stacked, name), getattr(apart, name), rtol=1e-13)
    np.testing.assert_array_equal(stacked.n_finite, apart.n_finite)
