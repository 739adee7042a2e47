"""The native CPU kernel of the plain estimator: a whole tile in one XLA FFI call.

The engine's XLA program for a tile is a `lax.scan` over the steps whose body XLA splits into
some 25 fused loops, each streaming its `(T,)` arrays through memory. The kernel in `plain.cc`
runs the same tile with the values of a few paths in registers through each step, and returns
the same `(8, K + 1, T / 512)` block statistics: `PlainEstimator(kernel="native")`, chosen by
`simulate(kernel="auto")` when the library is built and covers the run (`unsupported_reason`).

**Contract** (`plain_blocks`): the XLA side computes the tile's initial state `x(0)`
(`jaxcons._kernels.initial_states`); the draw tables (`draw_tables`) come with the estimator,
computed once on the host. The kernel draws `b(0)` and, for `k = 0..K-1`, takes the step: the
update of `consensus_rows`, the observation of `step_values` / `plain_obs`, the block trees of
`jaxcons._engine.reduce`, and the edge draws of step `k + 1` from the words of the run's
generator: the Threefry-2x32 words that `jaxcons._engine.rng.Threefry` defines, or the paths'
xoshiro128++ streams of `jaxcons._engine.rng_xoshiro.Xoshiro128pp` (seeded and carried inside the
kernel). The edge states, hence the random paths, are the XLA program's bit for bit.

**Rounding.** The kernel is compiled without fast-math and without floating-point contraction,
so each of its variants (`runnable_isas`: baseline x86-64, AVX2, AVX-512) computes the same bits
on any CPU. XLA's CPU backend, by contrast, fuses multiplies and adds into FMA instructions where
the CPU has them, so the two kernels agree to rounding (about `1e-7` relative per float32
operation), not bit for bit; each is bitwise reproducible by itself across chunk sizes, tiles
and devices, and the result records which ran (`metadata["kernel"]`).

**Build.** `jaxcons_native.so` is compiled when the package is installed (`build.py`, run by
the build hook; it needs a C++17 compiler and jaxlib's headers). Without it, or with
`JAXCONS_NATIVE=0` in the environment, everything runs on the XLA path (`JAXCONS_NATIVE` takes
`0` or `1`, `JAXCONS_NATIVE_ISA` one of `ISAS`; any other value is an `InputError`).
"""

from __future__ import annotations

import ctypes
import functools
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

#: The FFI target name of the kernel.
TARGET = "jaxcons_plain_tile"
#: Most edges the kernel takes (the packed edge states of a path fit two 32-bit words).
MAX_EDGES = 64
#: The instruction sets the library is compiled for (x86-64; elsewhere only "generic").
#: `JAXCONS_NATIVE_ISA` in the environment picks one instead of the widest the CPU runs.
ISAS = ("generic", "avx2", "avx512")
_HERE = Path(__file__).resolve().parent
_LIBRARY = _HERE / "lib" / "jaxcons_native.so"


def _load() -> tuple[object | None, str]:
    """`(library, "")` once the kernel is registered with XLA, else `(None, why not)`."""
    return _loaded()[:2]


@functools.lru_cache(maxsize=1)
def _loaded() -> tuple[object | None, str, str | None]:
    """`_load()` and the instruction set of the registered variant, decided once."""
    switch = os.environ.get("JAXCONS_NATIVE", "").strip()
    if switch not in ("", "0", "1"):
        from .._errors import InputError

        raise InputError(
            f"JAXCONS_NATIVE={switch!r} in the environment is not a valid value: use 0 (never the "
            "native kernel) or 1 (the native kernel where it runs; the same as unset)"
        )
    if switch == "0":
        return None, "disabled by JAXCONS_NATIVE=0", None
    if not _LIBRARY.exists():
        return None, f"the native library was not built ({_LIBRARY.name} is missing)", None
    try:
        lib = ctypes.CDLL(str(_LIBRARY))
        lib.jaxcons_native_isa.restype = ctypes.c_char_p
        lib.jaxcons_native_source_hash.restype = ctypes.c_char_p
    except OSError as exc:
        return None, f"the native library could not be loaded ({exc})", None
    built = lib.jaxcons_native_source_hash().decode()
    try:
        from .build import source_hash

        current = source_hash()
    except OSError:  # sources not installed: trust the library
        current = built
    if built != current:
        return (
            None,
            (
                "the native library was built from other sources (rebuild it: "
                "python src/jaxcons/_native/build.py, or reinstall the package)"
            ),
            None,
        )
    handler = lib.jaxcons_plain_tile
    chosen = lib.jaxcons_native_isa().decode()
    forced = os.environ.get("JAXCONS_NATIVE_ISA", "").strip()
    if forced and forced not in ISAS:
        from .._errors import InputError

        raise InputError(
            f"JAXCONS_NATIVE_ISA={forced!r} in the environment is not a variant: use one of "
            f"{', '.join(ISAS)}, or unset it (the widest this CPU runs)"
        )
    if forced:  # a chosen variant (benchmarks, tests), if this CPU runs it
        if forced not in ISAS or not lib.jaxcons_native_runs(forced.encode()):
            return None, f"JAXCONS_NATIVE_ISA={forced!r} is not a variant this CPU runs", None
        handler = getattr(lib, f"{TARGET}_{forced}")
        chosen = forced
    try:
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(handler), platform="cpu")
    except Exception as exc:  # noqa: BLE001 - an XLA without this FFI: run the XLA path
        return None, f"the native kernel could not be registered with XLA ({exc})", None
    return lib, "", chosen


def available() -> bool:
    """Whether the native kernel is built, loaded and registered."""
    return _load()[0] is not None


def native_status() -> str:
    """Whether plain Monte Carlo can run in the native CPU kernel: `"native (avx512)"` (or
    `avx2`, `generic`: the instruction set of the variant in use) when the kernel is built and
    loaded, else the reason it is not (not built, disabled by `JAXCONS_NATIVE=0`, ...).

    >>> import jaxcons as jc
    >>> isinstance(jc.native_status(), str)
    True
    """
    lib, why = _load()
    return f"native ({isa()})" if lib is not None else why


def runnable_isas() -> tuple[str, ...]:
    """The compiled variants this CPU runs (all of them compute the same bits)."""
    lib = _load()[0]
    if lib is None:
        return ()
    return tuple(i for i in ISAS if lib.jaxcons_native_runs(i.encode()))


@functools.cache
def _target(isa: str | None) -> str:
    """The FFI target of one compiled variant (registered on first use), or the dispatcher's."""
    if isa is None:
        return TARGET
    lib = _load()[0]
    if isa not in runnable_isas():
        raise ValueError(f"isa must be one of {runnable_isas()} on this CPU, got {isa!r}")
    name = f"{TARGET}_{isa}"
    jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
    return name


def isa() -> str | None:
    """The instruction set the kernel runs with (`"avx512"`, `"avx2"`, `"generic"`), or None."""
    return _loaded()[2]


def unsupported_reason(model, dtype, rng) -> str | None:
    """Why the kernel cannot run the plain estimator of `model` with state `dtype` and the
    generator `rng` (None if it can; whether the library is built: `native_status()`)."""
    from .._engine.rng import Threefry, Xoshiro128pp
    from .._network.iid import IIDModel
    from .._network.markov import MarkovModel

    if type(model) not in (IIDModel, MarkovModel):
        return (
            "the native kernel draws the edges of IIDModel and MarkovModel only, not "
            f"{type(model).__name__}"
        )
    if not isinstance(rng, Threefry | Xoshiro128pp):
        return f"the native kernel draws Threefry-2x32 and xoshiro128++ words only, not {rng.name}"
    e = model.graph.num_edges
    if not 1 <= e <= MAX_EDGES:
        return (
            f"the native kernel takes graphs with 1 to {MAX_EDGES} edges, this one has {e} "
            "(larger graphs run in the XLA program's array layout)"
        )
    if jnp.dtype(dtype) not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        return f"the native kernel runs float32 and float64 states, not {jnp.dtype(dtype)}"
    return None


#: The variants `kernel="auto"` takes: those that beat the XLA program on the processors they
#: were benchmarked on (`benchmarks/mc_throughput.py` and its results JSON). The baseline (SSE2)
#: build is not known to beat XLA, so auto leaves it to `kernel="native"`.
AUTO_ISAS = ("avx512", "avx2")


def resolve(kernel: str, model, dtype, rng) -> str:
    """`"native"` or `"xla"` for `simulate(kernel=...)`: `"auto"` takes the native kernel when
    it is available, covers the run and runs a variant in `AUTO_ISAS`; `"native"` insists
    (`InputError` saying why not)."""
    from .._errors import InputError

    if kernel == "xla":
        return "xla"
    why = unsupported_reason(model, dtype, rng)
    if why is None and not available():
        why = native_status()
    if why is None and kernel == "auto" and isa() not in AUTO_ISAS:
        return "xla"
    if why is None:
        return "native"
    if kernel == "native":
        raise InputError(f"kernel='native' cannot run: {why}; use kernel='xla' or 'auto'")
    return "xla"


def _table(model, prob_rows, caps_top: bool):
    """The kernel's draw table for groups of `model.draw_group` edges: uint32, shape `(G, R,
    2^g)`; `prob_rows(e0, s)` gives the `R` rows of on-probabilities (each `(s,)`) of the group
    of edges `e0 .. e0 + s - 1`. Row entries: for `g = 1`, `(floor(q 2^32), [q >= 1])`
    (`jaxcons._kernels.on_thresholds`, the one-edge draw); for `g > 1`, the group's cumulative
    mode thresholds (`jaxcons._network.base.mode_thresholds`) padded with `2^32 - 1` to `2^g - 1`
    entries, then the cap of the mode count (`top_mode` if `caps_top`, else `2^s - 1`)."""
    from .._kernels import on_thresholds
    from .._network.base import _groups, _mode_cum, _thresholds, _top

    g = model.draw_group
    slots = 1 << g
    groups = []
    for e0, s in _groups(model.graph.num_edges, g):
        rows = []
        for prob in prob_rows(e0, s):
            if g == 1:
                t, always = on_thresholds(prob)
                rows.append(jnp.stack([t[0], always[0].astype(jnp.uint32)]))
            else:
                cum = _mode_cum(prob)
                thr = _thresholds(cum)
                pad = jnp.full((slots - 1 - thr.shape[0],), 0xFFFFFFFF, jnp.uint32)
                cap = _top(cum) if caps_top else jnp.uint32((1 << s) - 1)
                rows.append(jnp.concatenate([thr, pad, jnp.reshape(cap, (1,))]))
        groups.append(jnp.stack(rows))
    return jnp.stack(groups)


def draw_tables(model):
    """`(table0, table)`: the kernel's draw tables of `b(0)` and of `b(k + 1)` given `b(k)`.

    `table0` has one row per group (the initial law, edges independent: `draw_initial`).
    `table` has one row per group for i.i.d. edges, and for two-state chains `2^g` rows, one per
    previous mode of the group (`draw_next`: edge `e` on with `1 - p_e` if it was on, else
    `q_e`; no mode of such a row has probability 0, so the cap is `2^s - 1`). See `_table` for
    the entries. Computed with `jnp`: concrete parameters give concrete tables (`simulate`
    computes them once, on the host), traced ones traced tables."""
    from .._network.markov import MarkovModel

    f64 = jnp.float64
    init = jnp.asarray(model.initial_on_prob(), f64)
    table0 = _table(model, lambda e0, s: [init[e0 : e0 + s]], caps_top=True)
    if not isinstance(model, MarkovModel):
        return table0, table0
    p_on = 1.0 - jnp.asarray(model.p, f64)  # P(on next | on)
    p_off = jnp.asarray(model.q, f64)  # P(on next | off)

    def rows(e0, s):
        out = []
        for r in range(1 << model.draw_group):  # previous mode r: bit j = edge e0 + j was on
            was_on = np.array([(r >> j) & 1 for j in range(s)], bool)
            out.append(jnp.where(was_on, p_on[e0 : e0 + s], p_off[e0 : e0 + s]))
        return out

    return table0, _table(model, rows, caps_top=False)


def host_draw_tables(model) -> tuple[np.ndarray, np.ndarray]:
    """`draw_tables(model)` computed in NumPy on the host (no XLA compilation): the same
    float64 operations in the same order (products over a group's edges left to right, then the
    running sum of the mode probabilities), hence the same thresholds, bit for bit (tested)."""
    from .._network.base import _groups
    from .._network.markov import MarkovModel

    g = model.draw_group
    slots = 1 << g
    two32 = 4294967296.0

    def entries(prob, caps_top):
        prob = np.asarray(prob, np.float64)
        if g == 1:
            q = prob[0]
            always = q >= 1
            t = 0.0 if always else np.floor(min(max(q, 0.0), 1.0) * two32)
            return [np.uint32(t), np.uint32(always)]
        s = prob.shape[0]
        probs = []
        for mode in range(1 << s):
            pm = None
            for i in range(s):
                f = prob[i] if (mode >> i) & 1 else 1.0 - prob[i]
                pm = f if pm is None else pm * f
            probs.append(pm)
        cum = np.cumsum(np.asarray(probs, np.float64))[:-1]
        thr = np.clip(np.floor(np.clip(cum, 0.0, 1.0) * two32), 0, 4294967295.0)
        cap = np.sum(cum < 1.0) if caps_top else (1 << s) - 1
        return list(thr.astype(np.uint32)) + [0xFFFFFFFF] * (slots - 1 - thr.shape[0]) + [cap]

    init = np.asarray(model.initial_on_prob(), np.float64)
    groups = _groups(model.graph.num_edges, g)
    table0 = np.array([[entries(init[e0 : e0 + s], True)] for e0, s in groups], np.uint32)
    if not isinstance(model, MarkovModel):
        return table0, table0
    p_on = 1.0 - np.asarray(model.p, np.float64)
    p_off = np.asarray(model.q, np.float64)
    table = []
    for e0, s in groups:
        rows = []
        for r in range(slots):
            was_on = np.array([(r >> j) & 1 for j in range(s)], bool)
            rows.append(entries(np.where(was_on, p_on[e0 : e0 + s], p_off[e0 : e0 + s]), False))
        table.append(rows)
    return table0, np.array(table, np.uint32)


def plain_blocks(est, ctx, isa: str | None = None):
    """The tile's block statistics, shape `(8, K + 1, T // 512)` float64 in `DEVICE_COLUMNS`
    order: what `jaxcons._engine.core.tile_outputs` computes for `est` (to rounding), by the
    native kernel (`isa`: one compiled variant, `runnable_isas()`; default the widest this CPU
    runs). With the tail diagnostic (`est.tail_lanes > 0`) the tuple `(blocks, tops)`, `tops`
    shape `(1, K + 1, (T // 512) lanes)`: the lane maxima of `||d||^2` (the `"top"` column
    `tail_d2`, `jaxcons._engine.core.lane_maxima`), which the kernel takes from the same
    per-path values as the block columns."""
    from .._estimators.base import BLOCK
    from .._estimators.plain import DEVICE_COLUMNS

    lib, why = _load()
    if lib is None:
        raise RuntimeError(f"the native kernel is not available: {why}")
    # the kernel's fixed layout: 512-path blocks, these columns in this order
    assert BLOCK == 512 and [c for c, _ in DEVICE_COLUMNS] == [
        "counts", "sum_X", "sum_X2", "sum_X4", "sum_d2", "sum_d4", "max_X2", "max_d2",
    ]  # fmt: skip
    from .._kernels import initial_states

    model = est.model
    x0 = initial_states(ctx.rng, ctx.key, ctx.index, model.graph.n, est.x_init, est.x0, est.dtype)
    table0, table = est.tables if est.tables is not None else draw_tables(model)
    graph = model.graph
    k = est.num_steps()
    t = ctx.index.shape[0]
    lanes = int(est.tail_lanes)
    call = jax.ffi.ffi_call(
        _target(isa),
        (
            jax.ShapeDtypeStruct((8, k + 1, t // BLOCK), jnp.float64),
            jax.ShapeDtypeStruct((k + 1, (t // BLOCK) * max(lanes, 1)), jnp.float64),
        ),
        vmap_method="sequential",
    )
    from .._engine.rng import Threefry, Xoshiro128pp
    from .._network.markov import MarkovModel

    if not isinstance(ctx.rng, Threefry | Xoshiro128pp):
        raise ValueError(unsupported_reason(model, est.dtype, ctx.rng))
    blocks, tops = call(
        ctx.key,
        ctx.index,
        ctx.valid,
        x0,
        jnp.asarray(table0, jnp.uint32),
        est.step_sizes,
        jnp.asarray(graph.weights, est.dtype),
        jnp.asarray(table, jnp.uint32),
        src=np.asarray(graph.src, np.int64),
        dst=np.asarray(graph.dst, np.int64),
        n=np.int64(graph.n),
        group=np.int64(model.draw_group),
        markov=isinstance(model, MarkovModel),
        rounds=np.int64(getattr(ctx.rng, "rounds", 20)),  # xoshiro128++: seeded by Threefry-20
        xoshiro=isinstance(ctx.rng, Xoshiro128pp),
        eps=np.float64(est.eps),
        lanes=np.int64(lanes),  # 0: no tail column (its one-entry buffer is not written)
    )
    return (blocks, tops[None]) if lanes else blocks
