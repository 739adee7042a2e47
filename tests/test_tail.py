"""The tail diagnostic (`jaxcons._tail`): the Pareto shape fit, the streaming top merge, and its
invariance to how the paths are batched."""

from __future__ import annotations

import functools
import math

import jax
import numpy as np
import pytest
import scipy.stats as st

import jaxcons as jc
from jaxcons import _native
from jaxcons import _tail as T

X0_TAIL = [5.0, 2.0, 1.0, 1.0]


@pytest.mark.parametrize("k", [-0.25, 0.0, 0.25, 0.5, 0.75, 1.0])
def test_gpd_fit_recovers_the_shape_of_generalized_pareto_samples(k):
    """On scipy's generalized Pareto samples of known shape: the Zhang-Stephens estimate is
    unbiased to within its spread over 40 samples of 2000 (mean within 3 standard errors of the
    truth), and each estimate is as close to the truth as scipy's maximum likelihood fit."""
    rng = np.random.default_rng(12)
    est, mle = [], []
    for i in range(40):
        x = st.genpareto.rvs(c=k, scale=3.0, size=2000, random_state=rng)
        est.append(T.gpd_fit(x)[0])
        if i < 8:
            mle.append(st.genpareto.fit(x, floc=0)[0])
    est = np.asarray(est)
    assert abs(est.mean() - k) < 3 * est.std() / math.sqrt(len(est)) + 0.01
    # the spread of the estimator: about (1 + k) / sqrt(n) for the MLE; allow 1.5x
    assert est.std() < 1.5 * (1 + max(k, 0)) / math.sqrt(2000) + 0.01
    assert np.all(np.abs(np.asarray(mle) - est[:8]) < 0.1)


def test_gpd_fit_scale_and_sigma():
    """The fit is scale-equivariant (values of any magnitude: no overflow) and gives sigma."""
    x = st.genpareto.rvs(c=0.3, scale=2.0, size=5000, random_state=np.random.default_rng(3))
    k1, s1 = T.gpd_fit(x)
    k2, s2 = T.gpd_fit(x * 1e280)
    assert k1 == pytest.approx(k2, rel=1e-9) and s2 == pytest.approx(s1 * 1e280, rel=1e-9)
    assert s1 == pytest.approx(2.0, rel=0.1)


def test_khat_of_top_uses_the_m_largest_over_the_next():
    """`khat_of_top` fits the m largest as exceedances over the (m + 1)-th, with the weakly
    informative prior; edge cases: no tail (all equal), too few values, non-finite values."""
    rng = np.random.default_rng(5)
    x = rng.pareto(1 / 0.4, size=20000) + 1.0  # Pareto tail: shape 0.4 above any threshold
    m = T.tail_size(20000)
    top = np.sort(x)[::-1][: m + 1]
    exc = top[:m] - top[m]
    k, _ = T.gpd_fit(exc)
    assert T.khat_of_top(rng.permutation(top), m) == pytest.approx(
        (m * k + 5.0) / (m + 10.0), rel=1e-12
    )
    assert abs(T.khat_of_top(top, m) - 0.4) < 0.2
    assert T.khat_of_top(np.full(m + 1, 7.0), m) == -math.inf
    assert math.isnan(T.khat_of_top(top[:m], m))  # fewer than m + 1 values
    assert math.isnan(T.khat_of_top(top[:4], 3))  # m < MIN_TAIL
    assert T.khat_of_top(np.r_[np.inf, top[:m]], m) == math.inf


def test_a_threshold_inside_an_atom_is_moved_to_its_top():
    """Copies of one contribution (equal up to rounding) at the threshold are an atom, not a
    tail: the fit uses the exceedances above the atom's top, so a light tail above an atom
    reads as light (a continuous fit to the near-zero exceedances reads as an extreme shape)."""
    rng = np.random.default_rng(8)
    m = 95
    atom = 1.0 + 1e-9 * rng.random(60)  # one value, as float32 rounding spreads it
    tail = 1.0 + 0.05 + st.genpareto.rvs(c=-0.2, scale=0.1, size=m + 1 - 60, random_state=rng)
    top = np.r_[tail, atom]
    got = T.khat_of_top(top, m)
    above = np.sort(tail)[::-1]
    want = T.gpd_khat(above - atom.max())
    assert got == pytest.approx(want, rel=1e-12) and got < 0.5
    naive = T.gpd_khat(np.sort(top)[::-1][:m] - np.sort(top)[::-1][m])
    assert naive > 2.0  # what the fit to all m exceedances says: the defect this rule removes
    assert T.khat_rows(np.sort(top)[::-1][None], m)[0] == pytest.approx(got, rel=1e-12)
    # an atom with fewer than MIN_TAIL values above it: no tail
    few = np.r_[1.5, 1.4, 1.3, np.full(m - 2, 1.0)]
    assert T.khat_of_top(few, m) == -math.inf == T.khat_rows(few[None], m)[0]


def test_sizes_and_limit():
    """PSIS's tail size and sample-size threshold; the group size keeps the tail entries of a
    run near TAIL_ENTRIES."""
    assert T.tail_size(100) == 20 and T.tail_size(10**6) == 3000
    assert T.khat_limit(100) == pytest.approx(0.5) and T.khat_limit(10**6) == 0.7
    assert T.khat_limit(10) == -math.inf
    assert T.tail_group(T.TAIL_ENTRIES) == 1 and T.tail_group(T.TAIL_ENTRIES + 1) == 2
    assert T.tail_group(2**31) == 512
    for p in (1, 100, 16384, 16385, 10**5, 10**6, 10**8):
        g = T.tail_group(p)
        assert g & (g - 1) == 0 and (g == 512 or T.tail_entries(p) <= T.TAIL_ENTRIES)


def test_streaming_top_equals_a_one_shot_sort():
    """Merging entries in any grouping and order keeps exactly the largest `keep` of every step
    (a one-shot sort of all of them), bit for bit; -inf fills steps with fewer entries."""
    rng = np.random.default_rng(9)
    vals = rng.standard_cauchy((6, 5000)) ** 2
    vals[2, :] = 3.0  # ties
    keep = 137
    ref = -np.sort(-vals, axis=1)[:, :keep]
    for cuts in ([5000], [1, 2, 4997], list(rng.multinomial(5000, np.ones(17) / 17))):
        perm = rng.permutation(5000)
        acc = T.TailTop(5, keep)
        start = 0
        for c in cuts:
            acc.merge(vals[:, perm[start : start + c]])
            start += c
        assert np.array_equal(acc.top, ref)
    small = T.TailTop(5, keep)
    small.merge(vals[:, :10])
    assert np.all(small.top[:, 10:] == -np.inf)
    assert np.array_equal(small.top[:, :10], -np.sort(-vals[:, :10], axis=1))


def _run(**kw):
    # one device: the chunk sizes below are whole tiles of one device (another test file of
    # the same worker may have given JAX several host devices)
    args = dict(paths=20000, steps=12, seed=4, progress=False, estimator="plain", kernel="xla",
                devices=jax.devices()[:1])  # fmt: skip
    args.update(kw)
    return jc.simulate(jc.IIDModel(jc.paper4(), 0.5), 1.05, [5.0, 2.0, 1.0, 1.0], **args)


def test_engine_tail_is_the_lane_maxima_of_the_paths():
    """The engine's tail (XLA program) equals the one from the kept trajectories: every path's
    `||d||^2` (runs of at most TAIL_ENTRIES paths), and its k_hat; guided runs have one too."""
    r = _run(paths=1024, keep_paths=1024)
    x = r.trajectories.astype(np.float64)  # (K + 1, N, P)
    d = x - x.mean(1, keepdims=True)
    d2 = np.einsum("kip,kip->kp", d, d)
    m = T.tail_size(1024)
    ref = np.array([T.khat_of_top(row, m) for row in d2])
    np.testing.assert_allclose(r.k_hat, ref, rtol=1e-6, atol=1e-6)
    g = jc.simulate(
        jc.IIDModel(jc.paper4(), 0.5), 1.05, [5.0, 2.0, 1.0, 1.0], paths=2048, steps=12,
        progress=False, estimator="guided",
    )  # fmt: skip
    assert g.k_hat is not None and g.k_hat.shape == (13,) and np.all(g.k_hat[1:] < 0.7)


@pytest.mark.parametrize("paths", [12000, 40000])
def test_tail_bitwise_invariant_to_chunks_and_resumable(paths, tmp_path):
    """k_hat is bitwise the same for any chunk size (tiles of 8192 paths: one chunk, or chunks
    of one and of two tiles), every path's value or grouped entries, and a run interrupted
    after its first chunk and resumed from the checkpoint gives the same bits."""
    a = _run(paths=paths)
    b = _run(paths=paths, chunk_size=8192)
    c = _run(paths=paths, chunk_size=16384)
    assert a.metadata["tile"] == 8192 and b.metadata["chunk_size"] == 8192
    assert np.array_equal(a.k_hat, b.k_hat) and np.array_equal(a.k_hat, c.k_hat)
    ck = tmp_path / "run.ckpt"

    def stop(done, total):
        if done < total:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(paths=paths, chunk_size=8192, checkpoint=ck, on_chunk=stop)
    resumed = _run(paths=paths, chunk_size=8192, checkpoint=ck)
    assert np.array_equal(resumed.k_hat, a.k_hat)
    assert list(resumed.trust_d2) == list(a.trust_d2)


@pytest.mark.skipif(not _native.available(), reason="native kernel not built")
def test_native_kernel_gives_the_same_tail():
    """The native kernel's lane maxima of ||d||^2 give the XLA program's k_hat (float64 states:
    the same paths, the values equal to rounding)."""
    import jax.numpy as jnp

    a = _run(paths=40000, dtype=jnp.float64)
    b = _run(paths=40000, dtype=jnp.float64, kernel="native")
    assert b.metadata["kernel"].startswith("native")
    np.testing.assert_allclose(a.k_hat, b.k_hat, rtol=1e-9, atol=1e-12)


def test_tail_bitwise_invariant_to_the_device_count():
    """1 and 3 host devices (a subprocess with 3 CPU devices: uneven shares) give the same k_hat
    and trust, plain (both kernels) and guided, with more paths than TAIL_ENTRIES (grouped
    entries)."""
    import os
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import jax
        jax.config.update("jax_num_cpu_devices", 3)
        import numpy as np, jaxcons as jc
        m = jc.MarkovModel(jc.paper4(), p=0.3, q=0.6)
        for kw in (dict(estimator="plain", kernel="xla"), dict(estimator="plain"),
                   dict(estimator="guided")):
            paths = 20000 if kw["estimator"] == "plain" else 3000
            rs = [jc.simulate(m, 1.1, [5, 2, 1, 1], paths=paths, steps=8, seed=4,
                              progress=False, devices=jax.devices()[:d], **kw)
                  for d in (1, 3)]
            for r in rs[1:]:
                assert np.array_equal(r.k_hat, rs[0].k_hat), kw
                assert list(r.trust_d2) == list(rs[0].trust_d2), kw
        print("OK")
    """)
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=400, env=env
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "OK" in out.stdout


def test_khat_rows_equals_the_fit_row_by_row():
    """The vectorised fit of all steps equals `khat_of_top` on each row (to rounding), the edge
    cases included (no tail, non-finite, too few non-zero, missing values)."""
    rng = np.random.default_rng(21)
    m = 60
    rows = [np.sort(rng.pareto(a, 4000) + 1)[::-1][: m + 1] for a in (0.8, 1.5, 3.0, 10.0)]
    rows += [np.sort(rng.random(4000))[::-1][: m + 1]]
    rows += [np.full(m + 1, 2.0), np.r_[np.inf, rows[0][1:]], np.r_[rows[1][:30], np.zeros(31)]]
    rows += [np.r_[rows[2][:50], np.full(11, -np.inf)]]
    ties = rows[3].copy()
    ties[40:] = ties[40]
    rows += [ties]
    top = np.asarray(rows)
    got = T.khat_rows(top, m, batch=3)
    ref = np.array([T.khat_of_top(r, m) for r in rows])
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)
    assert np.isinf(got[6]) and got[5] == -np.inf and np.isnan(got[7]) and np.isnan(got[8])


@pytest.mark.parametrize("lanes", [1, 2, 16, 512])
def test_lane_maxima_are_the_groups_maxima(lanes):
    """The XLA program's `"top"` reduction: entry `l` of block `b` is the largest of the block's
    paths `l, l + lanes, l + 2 lanes, ...`, against a loop over the groups."""
    from jaxcons._engine.core import lane_maxima

    v = np.random.default_rng(lanes).standard_normal((3, 2048)).astype(np.float32)
    got = np.asarray(lane_maxima(jax.numpy.asarray(v), lanes))
    want = np.empty((3, 4 * lanes), np.float32)
    for b in range(4):
        for lane in range(lanes):
            want[:, b * lanes + lane] = v[:, b * 512 + lane : (b + 1) * 512 : lanes].max(axis=1)
    np.testing.assert_array_equal(got, want)


@functools.cache  # the run without the tail column serves every group size
def _lane_tile(kernel: str, lanes: int):
    """One tile (1024 paths, 1000 real) of the plain estimator on paper4 with tail entries of
    `lanes` per block, float64 states: `(blocks, tops)`, or the blocks alone for `lanes = 0`."""
    import jax.numpy as jnp

    from jaxcons._engine.core import tile_outputs
    from jaxcons._engine.rng import Threefry
    from jaxcons._estimators.base import TileContext
    from jaxcons._estimators.plain import PlainEstimator

    with jax.enable_x64(True):
        est = PlainEstimator(
            model=jc.IIDModel(jc.paper4(), 0.5), x0=jnp.asarray(X0_TAIL, jnp.float64),
            step_sizes=jnp.full((12,), 1.05, jnp.float64), x_init="fixed", dtype=jnp.float64,
            eps=1e-6, tail=(lanes, 5, 6) if lanes else (0, 0, 0), kernel=kernel,
        )  # fmt: skip
        idx = jnp.arange(1024, dtype=jnp.uint32)
        ctx = TileContext(jnp.asarray([3, 9], jnp.uint32), idx, idx < 1000, Threefry())
        out = jax.jit(lambda e: tile_outputs(e, ctx))(est)
        return jax.tree_util.tree_map(np.asarray, out)


def _xla_lanes_512():
    # compiled once for every group size: at 512 lanes each path is its own group, and the
    # maxima of larger groups are maxima of these entries (a maximum does not depend on order)
    return _lane_tile("xla", 512)


@pytest.mark.float64
@pytest.mark.skipif(not _native.available(), reason="native kernel not built")
@pytest.mark.parametrize("lanes", [1, 2, 16, 512])
def test_native_lane_maxima_equal_the_xla_program(lanes):
    """One tile at every group size (lanes 1: 512 paths per group, the largest runs): the
    native kernel's tail entries equal the XLA program's lane maxima (float64 states: to
    rounding), and a kernel run without the tail column gives the same block statistics."""
    xb, per_path = _xla_lanes_512()
    assert per_path.shape == (1, 13, 1024)
    # entry l of block b: the largest of the block's paths l, l + lanes, l + 2 lanes, ...
    xt = per_path.reshape(1, 13, 2, 512 // lanes, lanes).max(axis=3).reshape(1, 13, 2 * lanes)
    nb, nt = _lane_tile("native", lanes)
    plain = _lane_tile("native", 0)
    assert nt.shape == (1, 13, 2 * lanes)
    np.testing.assert_array_equal(nb, plain)
    np.testing.assert_allclose(nb, xb, rtol=1e-11, atol=1e-11 * np.abs(xb).max())
    # ||d||^2 of a state near consensus cancels: rounding relative to the states' scale
    np.testing.assert_allclose(nt, xt, rtol=1e-12, atol=1e-14 * float(xt.max()))
