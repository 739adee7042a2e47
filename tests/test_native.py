"""The native CPU kernel of the plain estimator (`jaxcons._native`).

Checked against the XLA program on the same paths (to rounding, the XLA CPU backend fusing
multiply-adds), against the exact second moments, for bitwise agreement of its compiled
instruction-set variants, for the engine's invariances (chunks, devices), and for how
`simulate(kernel=...)` chooses and refuses it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcons as jc
from jaxcons import _native
from jaxcons._engine.core import tile_run
from jaxcons._engine.rng import Threefry, Xoshiro128pp
from jaxcons._errors import InputError
from jaxcons._estimators.base import TileContext
from jaxcons._estimators.plain import PlainEstimator, arrays_tile, resolve_kernel

HAVE_COMPILER = any(shutil.which(c) for c in ("c++", "g++", "clang++"))
needs_native = pytest.mark.skipif(
    not _native.available(), reason=f"native kernel: {_native.native_status()}"
)


def test_the_kernel_is_built_where_a_compiler_is():
    """A package installed on a machine with a C++ compiler carries the kernel (the build hook
    compiles it); the library refuses a build from other sources."""
    if not HAVE_COMPILER or os.environ.get("JAXCONS_NATIVE", "").strip() == "0":
        pytest.skip("no C++ compiler, or the kernel is disabled")
    status = _native.native_status()
    assert _native.available() and status.available, status
    assert str(status) == f"native ({status.variant})"
    assert "generic" in _native.runnable_isas()


def _blocks(model, *, kernel, k=20, t=1024, dtype=jnp.float32, x_init="fixed", x0=None,
            rounds=20, n_paths=None, steps=None, eps=1e-6, start=0, isa=None, isas=None,
            tables="host", rng=None, layout="rows"):  # fmt: skip
    """One tile's block statistics `(8, k + 1, t // 512)` by the XLA scan or the native kernel
    (`isas`: a list of them, one per compiled variant, from one program).
    `tables`: the native kernel's draw tables, `"host"` (computed on the host, as `simulate`
    does), `"traced"` (inside the program) or given."""
    if isinstance(tables, str):
        tables = model.draw_tables() if tables == "host" else None
    x0 = np.linspace(-1.0, 2.0, model.graph.n) if x0 is None else np.asarray(x0, float)
    s = np.full(k, 0.9) * (1 + 0.1 * np.sin(np.arange(k))) if steps is None else steps
    # the paths start + 0 .. n_paths - 1 are real, the last ones of the tile padding
    n_paths = t - 100 if n_paths is None else n_paths
    out = _tile(
        _Const((model, np.asarray(x0, dtype), np.asarray(s, dtype))), tables, np.uint32(start),
        n_paths=n_paths, kernel=kernel, dtype=dtype, x_init=x_init, eps=eps, layout=layout,
        t=t, rng=Threefry(rounds) if rng is None else rng, isas=(isa,) if isas is None else isas,
    )  # fmt: skip
    out = [np.asarray(o) for o in out]
    return out if isas is not None else out[0]


class _Const:
    """Arrays (a model, x0, the steps) as constants of the compiled tile, keyed by their values:
    tiles of equal inputs share one compiled program (arguments would make each program larger
    to compile)."""

    def __init__(self, tree):
        self.tree = tree
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        arrays = (np.asarray(v) for v in leaves)
        self._key = (treedef, tuple((a.dtype.str, a.shape, a.tobytes()) for a in arrays))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _Const) and self._key == other._key


@eqx.filter_jit
def _tile(const, tables, first, *, n_paths, t, rng, isas, **static):
    model, x0, steps = const.tree
    est = PlainEstimator(model=model, x0=jnp.asarray(x0), step_sizes=jnp.asarray(steps),
                         tables=tables, **static)  # fmt: skip
    idx = first + jnp.arange(t, dtype=jnp.uint32)
    ctx = TileContext(jnp.asarray([7, 42], jnp.uint32), idx, idx - first < jnp.uint32(n_paths), rng)
    return [_native.plain_blocks(est, ctx, isa=i) if i else tile_run(est, ctx) for i in isas]


def _counts(b):
    below = np.floor(b[0] / 2.0**20)
    return b[0] - below * 2.0**20, below


P4 = jc.paper4()
XO = Xoshiro128pp()
ER112 = jc.from_spec("er:24:0.2:1")
CASES = {
    "iid pairs": (jc.IIDModel(P4, 0.5), {}),
    "iid one edge per word": (jc.IIDModel(P4, 0.5, draw_group=1), {}),
    "iid four edges per word": (jc.IIDModel(P4, 0.5, draw_group=4), {}),
    "iid per-edge q with sure edges": (jc.IIDModel(P4, [0.3, 1.0, 0.45, 1.0], draw_group=4), {}),
    "iid per-edge q, pairs": (jc.IIDModel(P4, [0.3, 1.0, 0.45, 0.7], draw_group=2), {}),
    "iid per-edge q, one per word": (jc.IIDModel(P4, [0.3, 1.0, 0.45, 0.7], draw_group=1), {}),
    "markov pairs": (jc.MarkovModel(P4, 0.6, 0.9), {}),
    "markov one per word": (jc.MarkovModel(P4, 0.6, 0.9, draw_group=1), {}),
    "markov per edge, started on": (
        jc.MarkovModel(P4, [0.2, 0.5, 0.7, 0.9], [0.1, 0.3, 0.6, 0.95], init="on"),
        {},
    ),
    "markov started off": (jc.MarkovModel(P4, 0.3, 0.4, init="off"), {}),
    "float64 iid": (jc.IIDModel(P4, 0.5), {"dtype": jnp.float64}),
    "float64 markov, normal x0": (
        jc.MarkovModel(P4, 0.6, 0.9),
        {"dtype": jnp.float64, "x_init": "normal"},
    ),
    "uniform x0, threefry 13 rounds": (jc.IIDModel(P4, 0.5), {"x_init": "uniform", "rounds": 13}),
    "odd n and E, pairs": (jc.IIDModel(jc.cycle(5), 0.6, draw_group=2), {}),
    "odd E, four per word": (jc.IIDModel(jc.cycle(5), 0.6, draw_group=4), {}),
    "odd E, markov pairs": (jc.MarkovModel(jc.cycle(5), 0.3, 0.6, draw_group=2), {}),
    "cycle 32": (jc.IIDModel(jc.cycle(32), 0.6), {}),
    "two carry words, four per word": (jc.IIDModel(jc.cycle(40), 0.6, draw_group=4), {}),
    "two carry words, markov": (jc.MarkovModel(jc.cycle(36), 0.3, 0.6, draw_group=1), {"k": 4}),
    "64 edges, markov pairs": (jc.MarkovModel(jc.cycle(64), 0.3, 0.6), {"k": 4}),
    # many segments of steps (plain.cc: SEGMENT), the last one partial
    "xoshiro markov pairs, a long run": (
        jc.MarkovModel(P4, 0.6, 0.9),
        {"k": 290, "rng": XO, "steps": np.full(290, 0.05)},
    ),
    "complete graph, weights": (jc.IIDModel(jc.complete(5), 0.4), {"steps": np.full(20, 0.15)}),
    "one real path": (jc.IIDModel(P4, 0.5), {"n_paths": 1}),
    "far path indices, eps catching paths": (
        jc.IIDModel(P4, 0.5),
        {"start": 3_000_000_000, "eps": 0.5},
    ),
    # the paths' xoshiro128++ streams, seeded and carried inside the kernel
    "xoshiro iid pairs, far path indices": (
        jc.IIDModel(P4, 0.5),
        {"start": 4_000_000_000, "rng": XO},
    ),
    "xoshiro iid one edge per word": (jc.IIDModel(P4, 0.3, draw_group=1), {"rng": XO}),
    "xoshiro markov pairs": (jc.MarkovModel(P4, 0.6, 0.9), {"rng": XO}),
    "xoshiro markov one per word, started off": (
        jc.MarkovModel(jc.cycle(5), 0.3, 0.6, draw_group=1, init="off"),
        {"rng": XO},
    ),
    "xoshiro cycle 32, four per word": (jc.IIDModel(jc.cycle(32), 0.6), {"rng": XO}),
    "xoshiro two carry words, markov pairs": (
        jc.MarkovModel(jc.cycle(36), 0.3, 0.6),
        {"k": 4, "rng": XO},
    ),
    "xoshiro float64, normal x0": (
        jc.IIDModel(P4, 0.5),
        {"dtype": jnp.float64, "x_init": "normal", "rng": XO},
    ),
    # past 64 edges (the XLA program in its array layout): carry words built one by one, the
    # last one partly filled
    "100 edges, four per word": (jc.IIDModel(jc.cycle(100), 0.6), {"k": 6, "layout": "arrays"}),
    "xoshiro 97 edges, markov one per word": (
        jc.MarkovModel(jc.cycle(97), 0.3, 0.6, draw_group=1),
        {"k": 6, "rng": XO, "layout": "arrays"},
    ),
    # a random graph (in-degrees 2 to 10, 3.5 carry words): 112 edges
    "xoshiro random graph, 112 edges, markov pairs": (
        jc.MarkovModel(ER112, 0.3, 0.6),
        {"k": 6, "rng": XO, "layout": "arrays", "steps": np.full(6, 0.05)},
    ),
    "random graph, 112 edges, pairs, threefry 13": (
        jc.IIDModel(ER112, 0.7, draw_group=2),
        {"k": 6, "rounds": 13, "layout": "arrays", "steps": np.full(6, 0.05)},
    ),
    "xoshiro float64 random graph, normal x0": (
        jc.IIDModel(ER112, 0.8),
        dict(
            k=5, rng=XO, layout="arrays", steps=np.full(5, 0.05), x_init="normal", dtype=jnp.float64
        ),
    ),
}


@pytest.mark.float64
@needs_native
@pytest.mark.parametrize("name", list(CASES))
def test_native_tile_matches_the_xla_program(name):
    """Same paths, same statistics: integer counts equal (a path right at `eps` may flip), sums
    and maxima to float32 rounding (float64 states: to float64 rounding).

    From 32 edges on, the XLA reference runs in its array layout whatever layout the native
    kernel runs: the written-out program compiles in time growing with the edges, and the two
    XLA layouts give the same statistics to float64 rounding (test_arrays_layout.py)."""
    model, kw = CASES[name]
    ref = dict(kw, layout="arrays") if model.graph.num_edges >= 32 else kw
    a = _blocks(model, kernel="xla", **ref)
    b = _blocks(model, kernel="native", **kw)
    assert a.shape == b.shape == (8, kw.get("k", 20) + 1, 2)
    fa, ba = _counts(a)
    fb, bb = _counts(b)
    assert fa[0].sum() == kw.get("n_paths", 1024 - 100)  # the real paths, all finite at step 0
    np.testing.assert_array_equal(fa, fb)  # finite paths: no state is near overflow here
    assert np.abs(ba - bb).max() <= 1
    # X = max - min cancels near consensus: its rounding is relative to the state's scale,
    # so each column is compared to rounding of its largest value over the steps
    tol = 1e-11 if kw.get("dtype") == jnp.float64 else 2e-5
    for c in range(1, 8):
        np.testing.assert_allclose(b[c], a[c], rtol=tol, atol=tol * np.abs(a[c]).max())


@pytest.mark.float64
@needs_native
def test_native_tile_on_non_finite_states():
    """Overflowing and NaN states leave the counts and sums exactly where the XLA program leaves
    them: a path stops counting at the step its state stops being finite."""
    m = jc.IIDModel(P4, 0.9)
    for kw in (
        {"steps": np.full(60, 7.0), "k": 60},
        {"steps": np.full(300, 30.0), "k": 300, "dtype": jnp.float64},
        {"x0": [np.nan, 1.0, 2.0, 0.0]},
        {"x0": [np.inf, 1.0, 2.0, 0.0]},
    ):
        a = _blocks(m, kernel="xla", **kw)
        b = _blocks(m, kernel="native", **kw)
        fa, _ = _counts(a)
        fb, _ = _counts(b)
        assert np.abs(fa - fb).max() <= 2  # rounding may move an overflow by a step
        assert fa[0].sum() == fb[0].sum()
        both = (fa == fb).all(axis=-1)
        np.testing.assert_allclose(b[1:, both], a[1:, both], rtol=1e-4)


@pytest.mark.float64
@needs_native
def test_native_tile_signed_zeros():
    """X = max - min is +0 for states of zeros of either sign, as `jnp.maximum` orders them."""
    b = _blocks(jc.IIDModel(P4, 0.5), kernel="native", x0=[0.0, -0.0, 0.0, -0.0])
    assert not np.signbit(b[1]).any() and (b[1] == 0).all()
    np.testing.assert_array_equal(b, _blocks(jc.IIDModel(P4, 0.5), kernel="xla",
                                             x0=[0.0, -0.0, 0.0, -0.0]))  # fmt: skip


VARIANT_CASES = [
    "iid pairs",
    "markov pairs",
    "float64 markov, normal x0",
    "odd E, markov pairs",
    "two carry words, four per word",
    "xoshiro markov pairs",
    "xoshiro cycle 32, four per word",
    "xoshiro markov pairs, a long run",
    "xoshiro random graph, 112 edges, markov pairs",
    "random graph, 112 edges, pairs, threefry 13",
]


@pytest.mark.float64
@needs_native
@pytest.mark.parametrize("name", VARIANT_CASES)
def test_instruction_set_variants_agree_bit_for_bit(name):
    """Every compiled variant (baseline x86-64, AVX2, AVX-512) gives the same bits: no
    contraction, no fast-math, the same operation order."""
    model, kw = CASES[name]
    isas = _native.runnable_isas()
    outs = _blocks(model, kernel="native", isas=isas, **kw)
    for i, o in zip(isas[1:], outs[1:], strict=True):
        assert np.array_equal(o, outs[0], equal_nan=True), i


@needs_native
@pytest.mark.parametrize(
    "model",
    [jc.IIDModel(P4, 0.5), jc.MarkovModel(P4, 0.6, 0.9), jc.IIDModel(jc.cycle(6), 0.7)],
    ids=["iid", "markov", "cycle6"],
)
@pytest.mark.parametrize("rng", ["threefry2x32-20", "xoshiro128++"])
def test_native_simulation_against_exact_moments(model, rng):
    """`E||d(k)||^2` of the native kernel within 4.5 standard errors of the exact recursion at
    every step, and `E X(0)^2` exact."""
    x0 = 0.5 * np.arange(model.graph.n)  # exact in float32
    r = jc.simulate(model, 0.8, x0, paths=40_000, steps=25, seed=5, progress=False,
                    kernel="native", estimator="plain", exact="off", rng=rng)  # fmt: skip
    assert r.metadata["kernel"] == f"native ({_native.isa()})"
    assert r.metadata["rng"] == rng
    ex = jc.exact_second_moments(model, 0.8, x0, 25, return_matrices=False).d2
    z = (r.mean_d2 - ex) / np.where(r.se_d2 > 0, r.se_d2, np.inf)
    assert np.abs(z).max() < 4.5, np.abs(z).max()
    assert r.mean_X2[0] == pytest.approx((x0.max() - x0.min()) ** 2, rel=1e-12)


@needs_native
def test_native_and_xla_simulations_agree_to_rounding():
    m = jc.MarkovModel(P4, 0.6, 0.9)
    kw = dict(paths=5000, steps=30, seed=11, progress=False, estimator="plain", exact="off")
    rn = jc.simulate(m, 0.9, [5.0, 2, 1, 1], kernel="native", **kw)
    rx = jc.simulate(m, 0.9, [5.0, 2, 1, 1], kernel="xla", **kw)
    assert rx.metadata["kernel"] == "xla"
    np.testing.assert_allclose(rn.mean_X2, rx.mean_X2, rtol=1e-5)
    np.testing.assert_allclose(rn.mean_d2, rx.mean_d2, rtol=1e-5)
    np.testing.assert_allclose(rn.se_X2, rx.se_X2, rtol=1e-4)


@needs_native
@pytest.mark.parametrize("rng", ["threefry2x32-20", "xoshiro128++"])
def test_native_runs_are_invariant_to_chunks_and_devices(rng):
    """Bitwise: the blocks are the unit, wherever and in whatever batches they run (a path's
    xoshiro128++ stream is seeded from its global index in the kernel)."""
    m = jc.IIDModel(jc.cycle(7), 0.6)
    kw = dict(paths=5000, steps=15, seed=3, progress=False, estimator="plain", kernel="native",
              rng=rng)  # fmt: skip
    a = jc.simulate(m, 0.7, np.arange(7.0), **kw)
    b = jc.simulate(m, 0.7, np.arange(7.0), chunk_size=1536, **kw)
    c = jc.simulate(m, 0.7, np.arange(7.0), devices=jax.devices()[:1], chunk_size=700, **kw)
    for other in (b, c):
        for f in ("mean_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "frac_below_eps"):
            np.testing.assert_array_equal(getattr(a, f), getattr(other, f), err_msg=f)


#: A random graph past 64 edges (77, in-degrees 1 to 8), where the XLA program runs in its array
#: layout: low in-degrees keep that program (its in-edge buckets) small
PAST_64 = "er:20:0.2:2"


@needs_native
def test_native_past_64_edges_runs_in_the_array_layouts_tiles():
    """Past 64 edges the native kernel runs in the array layout's tiles (the initial states come
    from XLA one tile at a time) and the result records that layout: the XLA array layout's
    numbers to rounding, and bitwise the same whatever the chunks. `kernel="auto"` takes it
    there (a function of the arguments) wherever the variant is one auto takes."""
    m = jc.IIDModel(jc.from_spec(PAST_64), 0.8)
    assert m.graph.num_edges > 64
    x0 = np.linspace(0.0, 1.0, m.graph.n)
    kw = dict(paths=1500, steps=12, seed=5, progress=False, estimator="plain", exact="off")
    rn = jc.simulate(m, 0.05, x0, kernel="native", **kw)
    assert rn.metadata["kernel"] == str(_native.native_status())
    assert rn.metadata["tile"] == arrays_tile(m)
    assert rn.metadata["layout"] == "arrays"
    ra = jc.simulate(m, 0.05, x0, kernel="auto", **kw)
    auto = "native" if _native.native_status().reason is None else "xla"
    assert resolve_kernel("auto", m, jnp.float32, XO) == auto
    assert ra.metadata["kernel"] == (rn.metadata["kernel"] if auto == "native" else "xla")
    rx = jc.simulate(m, 0.05, x0, kernel="xla", **kw)
    assert rx.metadata["kernel"] == "xla"
    assert rx.metadata["layout"] == "arrays" and rx.metadata["rng"] == rn.metadata["rng"]
    np.testing.assert_allclose(rn.mean_X2, rx.mean_X2, rtol=1e-5)
    np.testing.assert_allclose(rn.mean_d2, rx.mean_d2, rtol=1e-5)
    rc = jc.simulate(m, 0.05, x0, kernel="native", chunk_size=600, **kw)
    for f in ("mean_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "frac_below_eps"):
        np.testing.assert_array_equal(getattr(rn, f), getattr(rc, f), err_msg=f)


def test_kernel_argument_is_checked():
    m = jc.IIDModel(P4, 0.5)
    with pytest.raises(InputError, match="kernel must be one of auto, native, xla"):
        jc.simulate(m, 1.0, [1.0, 0, 0, 0], paths=10, steps=2, kernel="fast", progress=False)
    with pytest.raises(InputError, match="kernel='native' cannot run: .*philox4x32-10"):
        jc.simulate(m, 1.0, [1.0, 0, 0, 0], paths=10, steps=2, kernel="native",
                    rng="philox4x32-10", progress=False)  # fmt: skip
    sys.path.insert(0, os.path.dirname(__file__))
    from node_failure_model import NodeFailureModel

    nf = NodeFailureModel(P4, 0.8)
    assert "NodeFailureModel" in _native.unsupported_reason(nf, jnp.float32, Threefry(20))
    r = jc.simulate(nf, 1.0, [1.0, 0, 0, 0], paths=500, steps=3, progress=False)
    assert r.metadata["kernel"] == "xla"  # auto falls back


@needs_native
def test_auto_takes_the_native_kernel_and_checkpoints_keep_to_one(tmp_path):
    m = jc.IIDModel(P4, 0.5)
    ck = tmp_path / "run.ckpt"
    kw = dict(paths=3000, steps=5, seed=1, progress=False, estimator="plain", checkpoint=ck)
    r = jc.simulate(m, 1.0, [5.0, 2, 1, 1], **kw)
    if _native.isa() in _native.AUTO_ISAS:
        assert r.metadata["kernel"] == f"native ({_native.isa()})"
        other = "xla"
    else:  # a processor whose native build is not known to beat the XLA program
        assert r.metadata["kernel"] == "xla"
        other = "native"
    with pytest.raises(jc.CheckpointError):
        jc.simulate(m, 1.0, [5.0, 2, 1, 1], kernel=other, **kw)


def test_disabled_by_environment():
    """Without the kernel (`JAXCONS_NATIVE=0`, as where the library is not built) `kernel="auto"`
    runs the XLA program, in the layout of the graph's size, with the generator it would have
    had: the same paths, the statistics to rounding."""
    big = jc.IIDModel(jc.from_spec(PAST_64), 0.8)
    x0 = np.linspace(0.0, 1.0, big.graph.n)
    kw = dict(paths=1500, steps=12, seed=5, progress=False, estimator="plain", exact="off")
    code = (
        "import json, numpy as np, jaxcons as jc, jaxcons._native as n;"
        "r = jc.simulate(jc.IIDModel(jc.paper4(), 0.5), 1.0, [1.0, 0, 0, 0], paths=500, "
        "steps=2, progress=False);"
        f"b = jc.simulate(jc.IIDModel(jc.from_spec({PAST_64!r}), 0.8), 0.05, "
        f"np.linspace(0.0, 1.0, {big.graph.n}), **{kw!r});"
        "print(json.dumps([n.available(), r.metadata['kernel'], b.metadata['kernel'], "
        "b.metadata['layout'], b.metadata['rng'], b.mean_X2.tolist(), b.mean_d2.tolist()]))"
    )
    env = dict(os.environ, JAXCONS_NATIVE="0")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    avail, small, kernel, layout, rng, x2, d2 = json.loads(out.stdout.splitlines()[-1])
    assert [avail, small, kernel, layout] == [False, "xla", "xla", "arrays"]
    here = jc.simulate(big, 0.05, x0, **kw)  # auto, with the kernel
    assert rng == here.metadata["rng"] == "xoshiro128++"
    np.testing.assert_allclose(x2, here.mean_X2, rtol=1e-5)
    np.testing.assert_allclose(d2, here.mean_d2, rtol=1e-5)


@pytest.mark.float64
@needs_native
def test_host_tables_give_the_traced_tables_results():
    """`simulate` hands the kernel tables computed once on the host; computed inside the
    program instead, the blocks are the same bits."""
    for model in (jc.MarkovModel(P4, 0.6, 0.9), jc.IIDModel(jc.cycle(5), 0.6, draw_group=4)):
        a = _blocks(model, kernel="native", tables="traced")
        b = _blocks(model, kernel="native", tables="host")
        np.testing.assert_array_equal(a, b)


#: A stand-in for plain.cc with the same exported handler and probe symbols per variant: the
#: build and dispatch logic under test do not depend on the kernel's body (which takes minutes
#: to compile). Its probe returns the reference value (`build.probe_value`).
STUB_PLAIN = r"""
#include <cstdint>
#include "xla/ffi/api/c_api.h"
#define JAXCONS_CAT2(a, b) a##_##b
#define JAXCONS_CAT(a, b) JAXCONS_CAT2(a, b)
extern "C" __attribute__((visibility("default"))) XLA_FFI_Error*
JAXCONS_CAT(jaxcons_plain_tile, JAXCONS_ARCH)(XLA_FFI_CallFrame*) { return nullptr; }
extern "C" __attribute__((visibility("default"))) uint32_t
JAXCONS_CAT(jaxcons_native_probe, JAXCONS_ARCH)() { return PROBE_VALUEu; }
"""


def _stub_sources(tmp_path):
    from jaxcons._native import build

    src = tmp_path / "src"
    src.mkdir()
    (src / "plain.cc").write_text(STUB_PLAIN.replace("PROBE_VALUE", str(build.probe_value())))
    shutil.copyfile(build.HERE / "dispatch.cc", src / "dispatch.cc")
    return src


@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler")
def test_a_variant_the_compiler_cannot_build_is_left_out(tmp_path, monkeypatch):
    """A compiler without one instruction set (here: a flag it refuses) still builds the
    library, without that variant; the dispatcher then never picks it. (The real dispatcher,
    `dispatch.cc`, linked with a stand-in for the kernel's source.)"""
    import ctypes
    import platform

    from jaxcons._native import build

    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip("the variants are x86-64 ones")
    variants = tuple(
        (n, ["-mno-such-instruction-set"] if n == "avx512" else f, vb)
        for n, f, vb in build.X86_VARIANTS
    )
    monkeypatch.setattr(build, "X86_VARIANTS", variants)
    monkeypatch.setitem(build.FALLBACK_FLAGS, "avx512", ["-mno-such-instruction-set"])
    lib = ctypes.CDLL(str(build.build(tmp_path / "out", root=_stub_sources(tmp_path))))
    lib.jaxcons_native_isa.restype = ctypes.c_char_p
    assert lib.jaxcons_native_runs(b"avx512") == 0
    assert lib.jaxcons_native_runs(b"generic") == 1
    assert lib.jaxcons_native_isa().decode() in ("avx2", "generic")
    assert not hasattr(lib, "jaxcons_plain_tile_avx512")
    assert hasattr(lib, "jaxcons_plain_tile_generic")


@pytest.mark.skipif(not HAVE_COMPILER, reason="no C++ compiler")
def test_an_up_to_date_library_is_not_compiled_again(tmp_path, monkeypatch):
    """`build` keeps (or copies from `lib/`) a library whose build key matches, without calling
    the compiler; a changed source, or other flags, changes the key and compiles again."""
    from jaxcons._native import build

    src = _stub_sources(tmp_path)
    log = tmp_path / "cxx.log"
    cxx = tmp_path / "cxx"
    cxx.write_text(f'#!/bin/sh\necho "$@" >> {log}\nexec {build.compiler()} "$@"\n')
    cxx.chmod(0o755)
    monkeypatch.setenv("CXX", str(cxx))

    def compiles():
        lines = log.read_text().splitlines() if log.exists() else []
        return sum(" -c " in f" {ln} " or ln.startswith("-shared") for ln in lines)

    first = build.build(src / build.SUBDIR, root=src)  # the in-place library (`lib/`)
    n = compiles()
    assert n >= 3 and first.read_bytes()
    key = (first.parent / (first.name + ".buildkey")).read_text()
    assert build.build(src / build.SUBDIR, root=src) == first and compiles() == n
    other = build.build(tmp_path / "wheel", root=src)  # another destination: copied
    assert compiles() == n and other.read_bytes() == first.read_bytes()
    assert (other.parent / (other.name + ".buildkey")).read_text() == key
    build.build(tmp_path / "forced", root=src, reuse=False)
    assert compiles() > n
    n = compiles()
    (src / "plain.cc").write_text((src / "plain.cc").read_text() + "// edited\n")
    build.build(src / build.SUBDIR, root=src)
    assert compiles() > n
    assert (first.parent / (first.name + ".buildkey")).read_text() != key
    n = compiles()
    monkeypatch.setattr(build, "COMMON", build.COMMON + ["-g0"])
    build.build(src / build.SUBDIR, root=src)
    assert compiles() > n


def test_the_build_key_follows_the_headers_contents_not_their_location(tmp_path):
    """pip builds an install in a fresh temporary environment each time: the same FFI headers
    under another path must give the same key (else every build compiles again), other header
    contents another key."""
    import shutil

    from jaxcons._native import build

    inc = build.ffi_include_dir()
    a = shutil.copytree(inc, tmp_path / "env-a" / "include")
    b = shutil.copytree(inc, tmp_path / "env-b" / "include")
    key = build.build_key("c++", a, build.X86_VARIANTS)
    assert build.build_key("c++", b, build.X86_VARIANTS) == key
    with open(b / "xla" / "ffi" / "api" / "ffi.h", "a") as f:
        f.write("// another jaxlib\n")
    assert build.build_key("c++", b, build.X86_VARIANTS) != key


@needs_native
def test_native_xoshiro_resumes_exactly(tmp_path):
    """A native xoshiro128++ run interrupted after a chunk and resumed (with another chunk size)
    gives the uninterrupted run's numbers bit for bit: each path's stream is seeded from its
    global index inside the kernel, so a chunk never depends on the chunks before it. A
    checkpoint is not resumed with another generator."""
    m = jc.MarkovModel(P4, 0.6, 0.9)
    one = jax.devices()[:1]
    kw = dict(paths=3 * 8192 + 700, steps=8, seed=4, progress=False, estimator="plain",
              kernel="native", rng="xoshiro128++", devices=one)  # fmt: skip
    ref = jc.simulate(m, 0.9, [5.0, 2, 1, 1], chunk_size=8192, **kw)
    ck = tmp_path / "run.ckpt"

    def stop(done, total):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        jc.simulate(m, 0.9, [5.0, 2, 1, 1], chunk_size=8192, checkpoint=ck, on_chunk=stop, **kw)
    assert ck.exists()
    seen = []
    resumed = jc.simulate(m, 0.9, [5.0, 2, 1, 1], chunk_size=16384, checkpoint=ck,
                          on_chunk=lambda done, total: seen.append(done), **kw)  # fmt: skip
    assert seen[0] == 8192 + 16384  # it went on from the first chunk
    for f in ("mean_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "max_d2", "frac_below_eps"):
        np.testing.assert_array_equal(getattr(resumed, f), getattr(ref, f), err_msg=f)
    other = dict(kw, rng="threefry2x32-20")
    with pytest.raises(jc.CheckpointError):
        jc.simulate(m, 0.9, [5.0, 2, 1, 1], checkpoint=ck, **other)


@pytest.mark.float64
@needs_native
def test_the_kernel_refuses_other_generators():
    """Called directly with a generator it does not draw (here Philox-4x32), the kernel refuses
    instead of drawing other words."""
    from jaxcons._engine.rng import Philox4x32

    with pytest.raises(ValueError, match="philox4x32-10"):
        _blocks(jc.IIDModel(P4, 0.5), kernel="native", isa=_native.isa(), rng=Philox4x32())
