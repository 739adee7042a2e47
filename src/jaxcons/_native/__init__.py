"""The native CPU kernel of the plain estimator: a whole tile in one XLA FFI call.

The engine's XLA program for a tile is a `lax.scan` over the steps whose body XLA splits into
some 25 fused loops, each streaming its `(T,)` arrays through memory. The kernel in `plain.cc`
runs the same tile with the values of a few paths in registers through each step. It is a
plug-in of the plain estimator: importing this module registers `NativeKernel` as the tile
kernel `"native"` (`jaxcons._estimators.plain.register_tile_kernel`), which
`PlainEstimator(kernel="native")` runs and `simulate(kernel="auto")` takes when the library is
built and covers the run (`unsupported_reason`). The plain estimator does not import this
module.

**Contract** (`plain_blocks`): the XLA side computes the tile's initial state `x(0)`
(`jaxcons._kernels.initial_states`); the draw tables (the model's `draw_tables()`,
`jaxcons._network.draw_tables`) come with the estimator, computed once on the host. The kernel draws
`b(0)` and, for `k = 0..K-1`, takes the step: the update of `consensus_rows`, the per-path
primitives of `plain_obs` (`PRIMITIVES`: `X`, the count word, `||d||^2`), the edge draws of step `k
+ 1` from the words of the run's generator (the Threefry-2x32 words that
`jaxcons._engine.rng.Threefry` defines, or the paths' xoshiro128++ streams of
`jaxcons._engine.rng_xoshiro.Xoshiro128pp`, seeded and carried inside the kernel). Which statistics
it reduces is the estimator's: `plain_blocks` hands the kernel each column's monomial of the
primitives (`jaxcons._estimators.plain.MONOMIALS`) and op (sum or max), and the kernel reduces them
by the block trees of `jaxcons._engine.reduce`. The edge states, hence the random paths, are the XLA
program's bit for bit. It takes graphs of any size up to `MAX_NODES` nodes and `MAX_EDGES` edges
(in-edge lists by destination, CSR); on those the XLA program runs in its array layout, the kernel
runs in that layout's tiles (`NativeKernel.tile_bounds`) and the result records that layout. Inside
a tile it runs chunk by chunk (the paths of a few registers), each chunk through a segment of steps
at a time with its states node by node in a compact slot, so a graph of a thousand nodes keeps a
chunk's states in the core's cache and a huge graph streams them in order. `kernel="auto"` takes it
on every run it covers (`NativeKernel.auto_unsupported_reason`): on the graphs the scale benchmark
measures, from 10^2 to 10^5 edges, memory-bound ones included, it runs faster than the XLA program
(`benchmarks/scale.py --targets`, `benchmarks/results/scale.json`).

**Rounding.** The kernel is compiled without fast-math and without floating-point contraction,
so each of its variants (`runnable_isas`: baseline x86-64, AVX2, AVX-512) computes the same bits
on any CPU. XLA's CPU backend, by contrast, fuses multiplies and adds into FMA instructions where
the CPU has them, so the two kernels agree to rounding (about `1e-7` relative per float32
operation), not bit for bit; each is bitwise reproducible by itself across chunk sizes, tiles
and devices, and the result records which ran (`metadata["kernel"]`, and the build's record in
`metadata["kernel_status"]`).

**Build.** `jaxcons_native.so` is compiled when the package is installed (`build.py`, run by
the build hook; it needs a C++17 compiler and jaxlib's headers). Without it, or with
`JAXCONS_NATIVE=0` in the environment, everything runs on the XLA path (`JAXCONS_NATIVE` takes
`0` or `1`, `JAXCONS_NATIVE_ISA` one of `ISAS`; any other value is an `InputError`).
`native_status()` says which variant runs, or why none does (a failed build leaves its reason
next to the library's place).
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import os
import platform
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._engine.rng import Threefry, Xoshiro128pp
from .._errors import InputError
from .._estimate import COUNT_SCALE
from .._estimators.base import BLOCK
from .._estimators.plain import (
    MONOMIALS,
    PRIMITIVES,
    TileKernel,
    arrays_tile,
    auto_layout,
    register_tile_kernel,
)
from .._kernels import initial_states
from .._network.iid import IIDModel
from .._network.markov import MarkovModel
from .build import source_hash

#: The FFI target name of the kernel.
TARGET = "jaxcons_plain_tile"
#: Most nodes and edges the kernel takes (plain.cc: `MAX_NODES`, `MAX_EDGES`; a block of 512
#: paths holds `(512 + C) N` states and `(512 + C) ceil(E / 32)` words of edge states, `C` the
#: paths of one chunk: 16 to 32).
MAX_NODES = 1 << 24
MAX_EDGES = 1 << 26
#: The instruction sets the library is compiled for (x86-64; elsewhere only "generic").
#: `JAXCONS_NATIVE_ISA` in the environment picks one instead of the widest the CPU runs.
ISAS = ("generic", "avx2", "avx512")
#: What each x86-64 variant needs of the compiler (the reason of a library without it).
LEVELS = {"avx2": "x86-64-v3", "avx512": "x86-64-v4"}
#: The variants `kernel="auto"` takes: those that beat the XLA program on the processors they
#: were benchmarked on (`benchmarks/mc_throughput.py` and its results JSON). The baseline (SSE2)
#: build is not known to beat XLA, so auto leaves it to `kernel="native"`.
AUTO_ISAS = ("avx512", "avx2")
#: The kernel's per-path primitives, in the order it passes them (plain.cc: `NPRIM`).
KERNEL_PRIMITIVES = ("X", "count", "d2")
_HERE = Path(__file__).resolve().parent
_LIBRARY = _HERE / "lib" / "jaxcons_native.so"
_FAILURE = _HERE / "lib" / "BUILD_FAILED.txt"  # build.FAILURE_FILE


@dataclasses.dataclass(frozen=True)
class NativeStatus:
    """Whether plain Monte Carlo can run in the native CPU kernel here (`native_status()`).

    **Fields:** `available`: the library is built, loaded and registered with XLA;
    `variant`: the instruction set of the variant in use (`"avx512"`, `"avx2"`, `"generic"`),
    None when not available; `reason`: why the kernel is not available, or why
    `kernel="auto"` does not take it (a variant outside `AUTO_ISAS`; a library built without
    the wider variants, and why), None when auto takes it; `compiled`: the variants the library
    has; `runnable`: those this CPU runs; `compiler`: the compiler that built it (None when not
    loaded). `str()` is the one-line summary: `"native (avx2)"`, or the reason."""

    available: bool
    variant: str | None
    reason: str | None
    compiled: tuple[str, ...] = ()
    runnable: tuple[str, ...] = ()
    compiler: str | None = None

    def to_dict(self) -> dict:
        """The fields as a JSON-serialisable dict (tuples as lists)."""
        d = dataclasses.asdict(self)
        d["compiled"] = list(self.compiled)
        d["runnable"] = list(self.runnable)
        return d

    def __str__(self) -> str:
        return f"native ({self.variant})" if self.available else str(self.reason)


def _check_environment() -> tuple[str, str]:
    """`(JAXCONS_NATIVE, JAXCONS_NATIVE_ISA)`, each checked (`InputError` for another value)."""
    switch = os.environ.get("JAXCONS_NATIVE", "").strip()
    if switch not in ("", "0", "1"):
        raise InputError(
            f"JAXCONS_NATIVE={switch!r} in the environment is not a valid value: use 0 (never the "
            "native kernel) or 1 (the native kernel where it runs; the same as unset)"
        )
    forced = os.environ.get("JAXCONS_NATIVE_ISA", "").strip()
    if forced and forced not in ISAS:
        raise InputError(
            f"JAXCONS_NATIVE_ISA={forced!r} in the environment is not a variant: use one of "
            f"{', '.join(ISAS)}, or unset it (the widest this CPU runs)"
        )
    return switch, forced


def _not_built() -> str:
    why = f"the native library was not built ({_LIBRARY.name} is missing)"
    try:
        failure = " ".join(_FAILURE.read_text().split())
    except OSError:
        return why
    return f"{why}: its build failed: {failure[:2000]}"


def _load() -> tuple[object | None, str]:
    """`(library, "")` once the kernel is registered with XLA, else `(None, why not)`."""
    return _loaded()[:2]


@functools.lru_cache(maxsize=1)
def _loaded() -> tuple[object | None, str, str | None]:
    """`_load()` and the instruction set of the registered variant, decided once."""
    switch, forced = _check_environment()
    if switch == "0":
        return None, "disabled by JAXCONS_NATIVE=0", None
    if not _LIBRARY.exists():
        return None, _not_built(), None
    try:
        lib = ctypes.CDLL(str(_LIBRARY))
        lib.jaxcons_native_isa.restype = ctypes.c_char_p
        lib.jaxcons_native_source_hash.restype = ctypes.c_char_p
    except OSError as exc:
        return None, f"the native library could not be loaded ({exc})", None
    built = lib.jaxcons_native_source_hash().decode()
    try:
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
    if forced:  # a chosen variant (benchmarks, tests), if this CPU runs it
        if not lib.jaxcons_native_runs(forced.encode()):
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


def _text(lib, name: str) -> str | None:
    f = getattr(lib, name, None)
    if f is None:
        return None
    f.restype = ctypes.c_char_p
    return f().decode()


def compiled_isas() -> tuple[str, ...]:
    """The variants the loaded library has (whether or not this CPU runs them)."""
    lib = _load()[0]
    if lib is None:
        return ()
    text = _text(lib, "jaxcons_native_compiled")
    return tuple(text.split(",")) if text else ()


def native_status() -> NativeStatus:
    """Whether plain Monte Carlo can run in the native CPU kernel here: a `NativeStatus`
    (`available`, `variant`: the instruction set in use, `reason`: why it is not available or
    why `kernel="auto"` does not take it; `str()` of it is `"native (avx2)"` or the reason).

    >>> import jaxcons as jc
    >>> s = jc.native_status()
    >>> isinstance(s.available, bool) and sorted(s.to_dict())[:3]
    ['available', 'compiled', 'compiler']
    """
    lib, why = _load()
    if lib is None:
        return NativeStatus(False, None, why)
    variant = isa()
    compiled = compiled_isas()
    compiler = _text(lib, "jaxcons_native_compiler")
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    return NativeStatus(
        available=True,
        variant=variant,
        reason=auto_reason(variant, compiled, compiler, x86=x86),
        compiled=compiled,
        runnable=runnable_isas(),
        compiler=compiler,
    )


def auto_reason(variant: str, compiled, compiler: str | None, *, x86: bool) -> str | None:
    """Why `kernel="auto"` does not take a library whose variant `variant` runs here (None if
    it does): a variant outside `AUTO_ISAS`, and, on x86-64, which wider variants the library
    lacks because its compiler (`compiler`) had no target for them."""
    if variant in AUTO_ISAS:
        return None
    reason = ""
    missing = [v for v in AUTO_ISAS if v not in compiled]
    if x86 and missing:
        levels = "/".join(LEVELS[v] for v in missing)
        reason = (
            f"the library was built without the {' and '.join(missing)} variant(s): its "
            f"compiler ({compiler or 'unknown'}) has no {levels} target (a newer GCC or Clang "
            "builds them); "
        )
    return reason + (
        f"the {variant} variant runs here, which kernel='auto' does not take (it takes "
        f"{', '.join(AUTO_ISAS)}; kernel='native' runs it)"
    )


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

    if type(model) not in (IIDModel, MarkovModel):
        return (
            "the native kernel draws the edges of IIDModel and MarkovModel only, not "
            f"{type(model).__name__}"
        )
    if not isinstance(rng, Threefry | Xoshiro128pp):
        return f"the native kernel draws Threefry-2x32 and xoshiro128++ words only, not {rng.name}"
    e, n = model.graph.num_edges, model.graph.n
    if not 1 <= e <= MAX_EDGES or n > MAX_NODES:
        return (
            f"the native kernel takes graphs with 1 to {MAX_EDGES} edges and at most "
            f"{MAX_NODES} nodes, this one has {e} edges and {n} nodes"
        )
    if jnp.dtype(dtype) not in (jnp.dtype(jnp.float32), jnp.dtype(jnp.float64)):
        return f"the native kernel runs float32 and float64 states, not {jnp.dtype(dtype)}"
    return None


class NativeKernel(TileKernel):
    """The tile kernel `"native"` (`jaxcons._estimators.plain.TileKernel`): `plain_blocks`."""

    name = "native"
    auto = True

    def unsupported_reason(self, model, dtype, rng) -> str | None:
        return unsupported_reason(model, dtype, rng)

    def unavailable_reason(self) -> str | None:
        return None if available() else str(native_status().reason)

    def auto_reason(self) -> str | None:
        return native_status().reason

    def auto_unsupported_reason(self, model, dtype, rng) -> str | None:
        # auto takes the kernel wherever it covers the run (unsupported_reason): it beats the
        # XLA program in both of its layouts on every graph size measured, the memory-bound
        # ones included (benchmarks/scale.py); where the library is not built, auto runs the
        # XLA program on the same paths (resolve_kernel: unavailable_reason)
        return None

    def tile_bounds(self, est):
        # the initial states of a tile come from XLA as one (N, T) array: on the graphs the XLA
        # program runs in the array layout, the array layout's tile bounds it
        if auto_layout(est.model) == "arrays":
            t = arrays_tile(est.model)
            return (t, t)
        return None

    def describe(self) -> str:
        return str(native_status())

    def record(self) -> dict:
        return native_status().to_dict()

    def run(self, est, ctx):
        return plain_blocks(est, ctx)


register_tile_kernel(NativeKernel())


def statistics_plan(est) -> tuple[list[int], list[int], int]:
    """The kernel's description of `est.columns()`: `(leaves, columns, top)`. `leaves`: the
    distinct monomials of the columns (`MONOMIALS`), 3 exponents each (`KERNEL_PRIMITIVES`
    order), flattened; `columns`: per block column, its leaf and op (0 sum, 1 max), flattened;
    `top`: the leaf of the `"top"` column (the tail diagnostic), -1 if none."""
    if tuple(PRIMITIVES) != KERNEL_PRIMITIVES:
        raise ValueError(f"the kernel computes {KERNEL_PRIMITIVES} per path, not {PRIMITIVES}")
    leaves: list[tuple[int, ...]] = []

    def leaf(name: str) -> int:
        if name not in MONOMIALS:
            raise ValueError(f"the column {name!r} has no monomial (MONOMIALS)")
        exps = tuple(int(e) for e in MONOMIALS[name])
        if exps not in leaves:
            leaves.append(exps)
        return leaves.index(exps)

    columns: list[int] = []
    tops = []
    for c in est.columns():
        if c.op == "top":
            tops.append(leaf(c.name))
        elif c.op in ("sum", "max"):
            columns += [leaf(c.name), 0 if c.op == "sum" else 1]
        else:
            raise ValueError(f"the native kernel reduces sum, max and top columns, not {c.op!r}")
    if len(tops) > 1:
        raise ValueError("the native kernel computes one top column at most")
    return [e for x in leaves for e in x], columns, (tops[0] if tops else -1)


def fused_columns(est, *, fuse: bool = True) -> int:
    """How many of `est.columns()`'s block columns the kernel reduces in fused passes (the
    columns of one primitive in one pass where they match a compiled signature; the others go
    by chunks of one op and power, the same bits): a check of the kernel's choice of passes."""
    lib, why = _load()
    if lib is None:
        raise RuntimeError(f"the native kernel is not available: {why}")
    leaves, columns, top = statistics_plan(est)
    f = getattr(lib, f"jaxcons_native_fused_columns_{isa()}")
    f.restype = ctypes.c_int64
    p = ctypes.POINTER(ctypes.c_int64)
    f.argtypes = [p, ctypes.c_int64, p, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64]
    f.argtypes += [ctypes.c_bool]
    lv = np.ascontiguousarray(leaves, np.int64)
    cv = np.ascontiguousarray(columns, np.int64)
    got = f(lv.ctypes.data_as(p), lv.size, cv.ctypes.data_as(p), cv.size, top,
            int(est.tail_lanes), bool(fuse))  # fmt: skip
    if got < 0:
        raise ValueError("the kernel refuses this statistics plan")
    return int(got)


def plain_blocks(est, ctx, isa: str | None = None, *, fuse: bool = True):
    """The tile's block statistics, shape `(C, K + 1, T // 512)` float64 in the order of
    `est.columns()` (`statistics_plan`): what `jaxcons._engine.core.tile_outputs` computes for
    `est` (to rounding), by the native kernel (`isa`: one compiled variant, `runnable_isas()`;
    default the widest this CPU runs). With the tail diagnostic (`est.tail_lanes > 0`) the
    tuple `(blocks, tops)`, `tops` shape `(1, K + 1, (T // 512) lanes)`: the lane maxima of the
    `"top"` column's monomial (`tail_d2`: `||d||^2`; `jaxcons._engine.core.lane_maxima`), which
    the kernel takes from the same per-path values as the block columns.

    `fuse`: the kernel reduces the columns of a primitive whose (power, op) pairs match one of
    its compiled signatures in one pass (plain.cc: `SIGNATURES`), the others in chunks of one
    op and power; False: the chunks only (the same bits: tested)."""
    lib, why = _load()
    if lib is None:
        raise RuntimeError(f"the native kernel is not available: {why}")

    leaves, columns, top = statistics_plan(est)

    model = est.model
    x0 = initial_states(ctx.rng, ctx.key, ctx.index, model.graph.n, est.x_init, est.x0, est.dtype)
    table0, table = est.tables if est.tables is not None else model.draw_tables(traced=True)
    graph = model.graph
    k = est.num_steps()
    t = ctx.index.shape[0]
    lanes = int(est.tail_lanes)
    call = jax.ffi.ffi_call(
        _target(isa),
        (
            jax.ShapeDtypeStruct((len(columns) // 2, k + 1, t // BLOCK), jnp.float64),
            jax.ShapeDtypeStruct((k + 1, (t // BLOCK) * max(lanes, 1)), jnp.float64),
        ),
        vmap_method="sequential",
    )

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
        jnp.asarray(est.eps, jnp.float64),  # an operand: a new threshold, the same program
        src=np.asarray(graph.src, np.int64),
        dst=np.asarray(graph.dst, np.int64),
        n=np.int64(graph.n),
        group=np.int64(model.draw_group),
        markov=isinstance(model, MarkovModel),
        rounds=np.int64(getattr(ctx.rng, "rounds", 20)),  # xoshiro128++: seeded by Threefry-20
        xoshiro=isinstance(ctx.rng, Xoshiro128pp),
        lanes=np.int64(lanes),  # 0: no tail column (its one-entry buffer is not written)
        leaves=np.asarray(leaves, np.int64),
        columns=np.asarray(columns, np.int64),
        top=np.int64(top),
        count_scale=np.float64(COUNT_SCALE),
        block=np.int64(BLOCK),
        fuse=bool(fuse),
    )
    return (blocks, tops[None]) if lanes else blocks
