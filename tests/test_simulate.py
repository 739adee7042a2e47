"""The Monte Carlo driver against brute-force second moments, and its invariances and errors."""

import contextlib
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import edge_laplacians_np, subgraphs

import jaxcons as jc
from jaxcons._engine import Threefry, tile_run
from jaxcons._estimators.base import TileContext
from jaxcons._estimators.plain import PlainEstimator
from jaxcons._network.base import unpack_bit

X0 = [5.0, 2.0, 1.0, 1.0]
SERIES = jc.SimulationResult.SERIES


def _same(a, b):
    return all(np.array_equal(getattr(a, k), getattr(b, k), equal_nan=True) for k in SERIES)


def _run(model, tau, **kw):
    base = dict(paths=4000, steps=6, seed=1, progress=False, estimator="plain")
    base.update(kw)
    x0 = base.pop("x0", X0)
    return jc.simulate(model, tau, x0, **base)


# ------------------------------------------------------------------ brute-force second moments
def exact_d2_iid(graph, q, tau, x0, steps):
    """E||d(k)||^2 by enumerating the 2^E subgraphs: S <- sum_s P(s) J W_s S W_s' J."""
    n = graph.n
    le = edge_laplacians_np(graph)
    j = np.eye(n) - np.ones((n, n)) / n
    ws, ps = [], []
    for s in subgraphs(graph.num_edges):
        ws.append(j @ (np.eye(n) - tau * np.tensordot(s.astype(float), le, 1)))
        ps.append(np.prod(np.where(s, q, 1 - q)))
    d = j @ np.asarray(x0)
    s_mat = np.outer(d, d)
    out = [np.trace(s_mat)]
    for _ in range(steps):
        s_mat = sum(p * w @ s_mat @ w.T for p, w in zip(ps, ws, strict=False))
        out.append(np.trace(s_mat))
    return np.array(out)


def exact_d2_markov(graph, p, q, tau, x0, steps):
    """E||d(k)||^2 for the Markov model from the 2^E-mode recursion
    Q_{s'}(k+1) = sum_s Pi[s, s'] J W_s Q_s(k) W_s' J, Q_s(0) = pi0(s) d0 d0' (stationary start)."""
    n = graph.n
    le = edge_laplacians_np(graph)
    j = np.eye(n) - np.ones((n, n)) / n
    modes = subgraphs(graph.num_edges)
    pe = np.array([[1 - q, q], [p, 1 - p]])  # state 0 = off
    pi = np.array(
        [
            [np.prod([pe[int(a), int(b)] for a, b in zip(s, t, strict=True)]) for t in modes]
            for s in modes
        ]
    )
    stat = q / (p + q)
    pi0 = np.array([np.prod(np.where(s, stat, 1 - stat)) for s in modes])
    ws = [j @ (np.eye(n) - tau * np.tensordot(s.astype(float), le, 1)) for s in modes]
    d = j @ np.asarray(x0)
    qs = [p0 * np.outer(d, d) for p0 in pi0]
    out = [sum(np.trace(m) for m in qs)]
    for _ in range(steps):
        moved = [w @ m @ w.T for w, m in zip(ws, qs, strict=False)]
        qs = [sum(pi[s, t] * moved[s] for s in range(len(modes))) for t in range(len(modes))]
        out.append(sum(np.trace(m) for m in qs))
    return np.array(out)


def test_brute_force_references_agree_when_memoryless():
    g = jc.paper4()
    a = exact_d2_iid(g, 0.6, 0.7, X0, 5)
    b = exact_d2_markov(g, 0.4, 0.6, 0.7, X0, 5)
    np.testing.assert_allclose(a, b, rtol=1e-12)


@pytest.mark.parametrize("kind", ["iid", "markov"])
@pytest.mark.parametrize("tau", [0.5, 1.0])
def test_mean_d2_matches_brute_force(kind, tau):
    """|MC mean - exact| <= 4 s.e. for k <= 20 on paper4 (2e5 paths; small k only)."""
    g = jc.paper4()
    steps = 20
    if kind == "iid":
        model = jc.IIDModel(g, 0.5)
        exact = exact_d2_iid(g, 0.5, tau, X0, steps)
    else:
        model = jc.MarkovModel(g, p=0.6, q=0.9)
        exact = exact_d2_markov(g, 0.6, 0.9, tau, X0, steps)
    r = jc.simulate(
        model, tau, X0, paths=200_000, steps=steps, seed=11, progress=False, estimator="plain"
    )
    assert r.mean_d2[0] == pytest.approx(exact[0], rel=1e-12) and r.se_d2[0] == 0
    z = (r.mean_d2[1:] - exact[1:]) / r.se_d2[1:]
    assert np.all(np.abs(z) < 4), z
    assert r.first_nonfinite_step is None and np.all(r.n_finite == 200_000)
    # E||d||^2 / N <= E X^2 <= 2 E||d||^2 holds for the estimates path by path
    assert np.all(r.mean_X2 <= 2 * r.mean_d2 + 1e-9) and np.all(r.mean_X2 >= r.mean_d2 / 4 - 1e-9)


# ------------------------------------------------------------------------------- invariances
def test_chunk_size_invariance_bitwise():
    """Chunks of 1 tile (a trip-count-1 tile loop), 3 tiles and 5 tiles give the same bits."""
    m = jc.MarkovModel(jc.paper4(), p=0.3, q=0.6)
    tile = 8192  # the plain estimator's largest tile
    paths = 4 * tile + 4464
    a = _run(m, 0.9, paths=paths, chunk_size=tile, devices=jax.devices()[:1])
    b = _run(m, 0.9, paths=paths, chunk_size=2 * tile + 1, devices=jax.devices()[:1])
    c = _run(m, 0.9, paths=paths, devices=jax.devices()[:1])
    assert a.metadata["chunk_size"] != b.metadata["chunk_size"] != c.metadata["chunk_size"]
    assert a.metadata["chunk_size"] == a.metadata["tile"]
    assert _same(a, b) and _same(a, c)


def test_seed_reproducible_and_distinct():
    m = jc.IIDModel(jc.paper4(), 0.5)
    a, b, c = _run(m, 1.0), _run(m, 1.0), _run(m, 1.0, seed=2)
    assert _same(a, b)
    assert not np.array_equal(a.mean_d2, c.mean_d2)


def test_jit_and_eager_agree():
    m = jc.MarkovModel(jc.paper4(), p=0.3, q=0.6)
    with jax.enable_x64(True):
        est = PlainEstimator(
            model=m,
            x0=jnp.asarray(X0, jnp.float32),
            step_sizes=jnp.full((2,), 0.8, jnp.float32),
            x_init="fixed",
            dtype=jnp.dtype(jnp.float32),
            eps=1e-6,
        )
        idx = jnp.arange(512, dtype=jnp.uint32)
        ctx = TileContext(jnp.asarray(jc._kernels.seed_key_words(3)), idx, idx < 500, Threefry())
        jitted = np.asarray(jax.jit(lambda e: tile_run(e, ctx))(est))
        with jax.disable_jit():
            eager = np.asarray(tile_run(est, ctx))
    # counts (edge draws, exact consensus) are bitwise equal; the float32 sums may differ in the
    # last bit because XLA fuses (and may contract to FMA) differently from op-by-op execution
    assert jitted.shape == (8, 3, 1)  # the combined counts column, then the sums and maxima
    assert np.array_equal(jitted[:1], eager[:1])
    np.testing.assert_allclose(jitted, eager, rtol=1e-6)


def test_float64_states_follow_the_float32_run():
    """Same draws, so the float64 and float32 runs differ by rounding only."""
    m = jc.IIDModel(jc.paper4(), 0.5)
    a = _run(m, 0.37)
    b = _run(m, 0.37, dtype=jnp.float64)
    assert b.metadata["dtype"] == "float64" and a.metadata["dtype"] == "float32"
    np.testing.assert_allclose(a.mean_d2, b.mean_d2, rtol=1e-5)
    assert not np.array_equal(a.mean_d2, b.mean_d2)


def test_exp_variant_equals_plain_at_mapped_tau():
    m = jc.IIDModel(jc.paper4(), 0.5)
    sched = jc.Schedule([0.8, 1.3], variant="exp")
    assert _same(_run(m, sched), _run(m, sched.as_plain()))


@pytest.mark.parametrize("p,q", [(0.5, 0.5), (0.25, 0.75)])
def test_memoryless_markov_equals_iid(p, q):
    """Shared uniforms: with 1 - p == q the edge draws are bitwise those of the i.i.d. model, so
    the runs agree to float32 rounding (the two compiled programs may round differently)."""
    mk, mi = jc.MarkovModel(jc.paper4(), p=p, q=q), jc.IIDModel(jc.paper4(), q)
    kw = jc._kernels.seed_key_words(1)
    idx = jnp.arange(2000, dtype=jnp.uint32)
    gen = Threefry()
    with jax.enable_x64(True):
        w = gen.words((), kw, idx, 0, 4)[0]
        bm, bi = mk.draw_initial(w), mi.draw_initial(w)
        for k in range(1, 4):
            w = gen.words((), kw, idx, k, 4)[0]
            bm, bi = mk.draw_next(w, bm), mi.draw_next(w, bi)
            assert np.array_equal(np.asarray(bm[0]), np.asarray(bi[0]))
            assert np.asarray(unpack_bit(bm, 3)).mean() > 0
    a, b = _run(mk, 0.9), _run(mi, 0.9)
    assert np.array_equal(a.frac_below_eps, b.frac_below_eps)
    for k in ("mean_X", "mean_X2", "mean_d2", "se_d2"):
        np.testing.assert_allclose(getattr(a, k), getattr(b, k), rtol=1e-6)


def test_kept_trajectories_agree_with_statistics():
    m = jc.IIDModel(jc.paper4(), 0.5)
    r = _run(m, 1.0, paths=16, keep_paths=16, steps=5)
    tr = r.trajectories
    assert tr.shape == (6, 4, 16) and np.all(tr[0] == np.asarray(X0)[:, None])
    big_x = tr.max(axis=1).astype(np.float64) - tr.min(axis=1)
    np.testing.assert_allclose(r.mean_X2, (big_x**2).mean(axis=1), rtol=1e-6)
    d2 = ((tr - tr.mean(axis=1, keepdims=True)) ** 2).sum(axis=1)
    np.testing.assert_allclose(r.mean_d2, d2.mean(axis=1), rtol=1e-5)


def test_random_initial_states():
    m = jc.IIDModel(jc.paper4(), 0.5)
    r = jc.simulate(
        m, 0.5, None, x_init="uniform", paths=20000, steps=1, progress=False, keep_paths=512
    )
    u = r.trajectories[0]
    assert np.all((u > 0) & (u < 1))
    assert abs(u.mean() - 0.5) < 4 * np.sqrt(1 / 12 / u.size)
    r = jc.simulate(
        m, 0.5, None, x_init="normal", paths=20000, steps=1, progress=False, estimator="plain"
    )
    # E||d(0)||^2 = (N - 1) for i.i.d. standard normal entries
    assert abs(r.mean_d2[0] - 3.0) < 4 * r.se_d2[0]


def test_nonfinite_states_are_reported():
    m = jc.IIDModel(jc.complete(4), 0.9)
    r = _run(m, 40.0, steps=40)
    assert r.first_nonfinite_step is not None
    k = r.first_nonfinite_step
    assert r.frac_nonfinite[k] > 0 and r.frac_nonfinite[-1] == 1.0
    assert np.all(r.frac_nonfinite[:k] == 0)
    assert any("non-finite" in w for w in r.warnings)
    assert any("no finite path" in w for w in r.warnings)
    finite_steps = r.n_finite > 0
    assert np.all(np.isfinite(r.mean_X2[finite_steps]))
    assert np.all(np.isnan(r.mean_X2[~finite_steps]))


# ------------------------------------------------------------------------------ checkpoints
def test_checkpoint_resume_equals_uninterrupted(tmp_path):
    m = jc.IIDModel(jc.paper4(), 0.5)
    tile = 8192  # the plain estimator's largest tile
    paths = 3 * tile + 1808  # four chunks of one tile (on one device)
    one = jax.devices()[:1]
    ref = _run(m, 1.1, paths=paths, chunk_size=tile, devices=one)
    ck = tmp_path / "run.ckpt"
    calls = []

    def stop_after_two(done, total):
        calls.append(done)
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(
            m,
            1.1,
            paths=paths,
            chunk_size=tile,
            checkpoint=ck,
            on_chunk=stop_after_two,
            devices=one,
        )
    assert ck.exists() and len(calls) == 2 and calls[1] == 2 * calls[0] < paths
    resumed = _run(m, 1.1, paths=paths, chunk_size=2 * tile, checkpoint=ck, devices=one)
    assert _same(ref, resumed)
    again = _run(m, 1.1, paths=paths, checkpoint=ck, on_chunk=lambda *a: pytest.fail("reran"))
    assert _same(ref, again)
    with pytest.raises(jc.CheckpointError, match="different parameters.*seed"):
        _run(m, 1.1, paths=paths, checkpoint=ck, seed=9)
    (tmp_path / "junk").write_text("not a checkpoint")
    with pytest.raises(jc.CheckpointError, match="not a readable"):
        _run(m, 1.1, checkpoint=tmp_path / "junk")


# ------------------------------------------------------------------------------- bad inputs
BAD = [
    (dict(paths=0), "paths must be an integer in \\[1,"),
    (dict(paths=2.5), "paths must be an integer"),
    (dict(steps=0), "steps must be an integer in \\[1,"),
    (dict(seed=-1), "seed must be an integer in \\[0, 2\\^64\\)"),
    (dict(dtype=jnp.int32), "dtype must be float32 or float64"),
    (dict(x_init="gauss"), "x_init must be one of fixed, normal, uniform"),
    (dict(x0=[1.0, 2.0]), "x0 must have shape \\(4,\\)"),
    (dict(x0=[1.0, np.nan, 0, 0]), "x0 must be finite"),
    (dict(x0=None), "x0 .* is required when x_init='fixed'"),
    (dict(x_init="normal"), "x0 must be None when x_init='normal'"),
    (dict(eps=-1.0), "eps must be a finite number >= 0"),
    (dict(keep_paths=5000), "keep_paths must be an integer in \\[0, 1024\\]"),
    (dict(chunk_size=0), "chunk_size must be an integer >= 1"),
    (dict(rng="mt19937"), "rng must be one of"),
    (dict(estimator="best"), "estimator must be one of plain, guided, auto"),
    (dict(exact="maybe"), "exact must be one of auto, on, off"),
    (dict(x0=[1e39, 0, 0, 0]), "overflows"),
    (dict(devices=[]), "devices must not be empty"),
    (dict(on_chunk=3), "on_chunk must be callable"),
]


@pytest.mark.parametrize(
    "kw,msg", BAD, ids=[m.split(" ")[0] + str(i) for i, (_, m) in enumerate(BAD)]
)
def test_bad_inputs(kw, msg):
    with pytest.raises(jc.InputError, match=msg):
        _run(jc.IIDModel(jc.paper4(), 0.5), 1.0, **kw)


def test_bad_model_and_schedule():
    with pytest.raises(jc.InputError, match="model must be a jaxcons network model"):
        jc.simulate("paper4", 1.0, X0, paths=10, steps=1)
    with pytest.raises(jc.InputError, match="tau .* must lie in"):
        jc.simulate(jc.IIDModel(jc.paper4(), 0.5), -1.0, X0, paths=10, steps=1)


def test_no_spanning_tree_warns():
    g = jc.Graph(3, [(0, 1)])
    with pytest.warns(UserWarning, match="without assumption \\(A1\\).*\\[2\\]"):
        r = jc.simulate(
            jc.IIDModel(g, 0.5), 0.5, [1.0, 0.0, 0.0], paths=100, steps=2, progress=False
        )
    assert any("A1" in w for w in r.warnings)


# --------------------------------------------------------------------------------- devices
def test_device_count_invariance_bitwise():
    """1 and 3 host devices (one subprocess with 3 CPU devices: uneven shares of the tiles)
    give identical results."""
    code = textwrap.dedent("""
        import jax
        jax.config.update("jax_num_cpu_devices", 3)
        import numpy as np, jaxcons as jc
        m = jc.MarkovModel(jc.paper4(), p=0.3, q=0.6)
        rs = [jc.simulate(m, 1.0, [5, 2, 1, 1], paths=9000, steps=5, seed=4, progress=False,
                          estimator="plain",
                          devices=jax.devices()[:d]) for d in (1, 3)]
        # and a graph past the written-out size: the native kernel (auto) and the XLA
        # program's array layout (the fallback without the library)
        big = jc.MarkovModel(jc.cycle(100), p=0.3, q=0.6)
        groups = [rs]
        for kernel in ("auto", "xla"):
            rb = [jc.simulate(big, 0.4, np.arange(100.0), paths=2500, steps=3, seed=4,
                              progress=False, estimator="plain", exact="off", kernel=kernel,
                              devices=jax.devices()[:d]) for d in (1, 3)]
            assert rb[0].metadata["layout"] == "arrays"
            groups.append(rb)
        assert groups[2][0].metadata["kernel"] == "xla"
        for group in groups:
            for r in group[1:]:
                for k in jc.SimulationResult.SERIES:
                    assert np.array_equal(getattr(r, k), getattr(group[0], k), equal_nan=True), k
        print("OK", [r.metadata["devices"] for r in rs])
    """)
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "OK [1, 3]" in out.stdout


def test_a_model_without_array_draws_is_refused_past_the_written_out_size():
    """Models with array draws have no edge cap; one without (written out edge by edge) is
    refused at once past ROWS_MAX_EDGES, naming the edge count and what is missing."""
    from node_failure_model import NodeFailureModel

    from jaxcons._engine.budget import ROWS_MAX_EDGES

    n = ROWS_MAX_EDGES + 1
    big = NodeFailureModel(jc.cycle(n), 0.5)
    with pytest.raises(jc.InputError, match=f"limited to {ROWS_MAX_EDGES} edges.*has {n}"):
        jc.simulate(big, 0.5, None, x_init="normal", paths=10, steps=2, progress=False)


def test_metadata_records_the_xla_options_that_compiled_the_program():
    from jaxcons._engine.core import compiler_options
    from jaxcons._estimators.guided import guided_compiler_options

    m = jc.IIDModel(jc.paper4(), 0.5)
    kw = dict(paths=512, steps=3, seed=1, progress=False)
    plain = jc.simulate(m, 1.0, [5.0, 2.0, 1.0, 1.0], estimator="plain", kernel="xla", **kw)
    assert plain.metadata["xla_options"] == dict(sorted(compiler_options().items()))
    guided = jc.simulate(m, 1.0, [5.0, 2.0, 1.0, 1.0], estimator="guided", **kw)
    assert guided.metadata["xla_options"] == dict(sorted(guided_compiler_options().items()))
    if jc.native_status().available:
        native = jc.simulate(m, 1.0, [5.0, 2.0, 1.0, 1.0], estimator="plain", kernel="native", **kw)
        assert native.metadata["xla_options"] is None  # its tiles run no XLA program


@contextlib.contextmanager
def _compilations():
    """The XLA compilations (their durations) made inside the block."""
    compiles = []

    def listen(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        yield compiles
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


@pytest.mark.parametrize(
    "estimator,kernel", [("plain", "xla"), ("plain", "native"), ("guided", "auto")]
)
def test_a_sweep_over_the_run_values_runs_the_same_program(estimator, kernel):
    """A sweep over initial states, `eps`, path counts (within one tile size), step sizes,
    seeds, edge probabilities or weights compiles once: none of them is part of the compiled
    program's key (the threshold that follows `x0` and the tail's entry count that follows
    the path count are an operand and host-side only)."""
    if kernel == "native" and not jc.native_status().available:
        pytest.skip(f"native kernel: {jc.native_status()}")
    m = jc.IIDModel(jc.paper4(), 0.5)
    kw = dict(estimator=estimator, kernel=kernel)
    first = _run(m, 1.0, **kw)
    with _compilations() as compiles:
        other_x0 = _run(m, 1.0, x0=[4.0, 3.0, 1.0, 0.0], **kw)
        other_eps = _run(m, 1.0, eps=2.0, **kw)
        fewer = _run(m, 1.0, paths=3000, **kw)
        for model, tau, seed in (
            (m, 1.1, 1),  # the step size
            (m, 1.0, 2),  # the seed
            (jc.IIDModel(jc.paper4(), 0.7), 1.0, 1),  # the edge probabilities
            (
                jc.IIDModel(jc.Graph(4, [(0, 1), (1, 2), (2, 1), (2, 3)], [0.5, 1, 2, 1]), 0.5),
                1.0,
                1,
            ),
        ):
            _run(model, tau, seed=seed, **kw)
    assert compiles == []
    assert first.metadata["tile"] == fewer.metadata["tile"]
    # the operands took effect: another spread, another threshold, fewer paths
    assert other_x0.mean_X2[0] == 16.0 and first.mean_X2[0] == 16.0
    assert not np.array_equal(other_x0.mean_d2, first.mean_d2)
    assert np.array_equal(other_eps.mean_X2, first.mean_X2)
    assert np.all(other_eps.frac_below_eps >= first.frac_below_eps)
    assert np.any(other_eps.frac_below_eps > first.frac_below_eps)
    assert fewer.paths == 3000


def test_chunks_that_round_to_the_same_tile_slots_share_one_program():
    """The program holds a power of two of tile slots per device (`Plan.slots`) and runs as
    many as a chunk needs: 5 and 7 tiles of 8192 paths run in one program of 8 slots, with the
    same numbers as chunks of one tile (another program)."""
    from jaxcons._engine.core import make_plan
    from jaxcons._estimators.plain import PlainEstimator

    m = jc.IIDModel(jc.paper4(), 0.5)
    est = PlainEstimator(
        model=m, x0=jnp.zeros(4), step_sizes=jnp.ones(3), x_init="fixed", dtype=jnp.float32, eps=0.0
    )
    for paths in (1, 511, 4096, 40_000, 57_000, 65_536, 70_000, 10**6):
        for d in (1, 2, 3):
            plan = make_plan(est, paths, devices=tuple(range(d)))
            ntiles = plan.per_dev // plan.tile
            assert plan.slots >= ntiles and plan.slots < 2 * ntiles
            assert plan.slots & (plan.slots - 1) == 0
    kw = dict(paths=40_000, steps=6, estimator="plain", kernel="xla")
    five = _run(m, 1.0, **kw)
    assert five.metadata["tile"] == 8192 and five.metadata["chunk_size"] == 5 * 8192
    with _compilations() as compiles:
        seven = _run(m, 1.0, **{**kw, "paths": 57_000})
    assert compiles == [] and seven.metadata["chunk_size"] == 7 * 8192
    assert _same(five, _run(m, 1.0, **kw, chunk_size=8192))
