"""The Monte Carlo simulator: `simulate`.

`simulate` validates its arguments (`_check_args`), builds the estimator (`_make_estimator`, the
one place where the estimator is chosen), plans the batching (`jaxcons._engine.make_plan`),
builds the fingerprint and metadata once (`_describe`), and hands the run to the path engine
(`jaxcons._engine.run`: chunks, devices, processes, checkpoints, progress). See the engine for
how paths are spread over devices and why the numbers do not depend on it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from . import _selfcheck
from ._distributed import check_same_everywhere
from ._engine import Plan, budget, make_plan, run, trace
from ._engine.budget import check_program_size
from ._engine.core import program_options
from ._engine.rng import GENERATORS, AbstractGenerator, as_generator, seed_key_words
from ._errors import InputError
from ._estimate import BLOCK, effective_eps
from ._estimators.base import AbstractEstimator
from ._estimators.guided import GuidedEstimator
from ._estimators.guided_dispatch import guided_generator
from ._estimators.guided_simulate import choose, guided_result
from ._estimators.plain import (
    TILE_KERNELS,
    PlainEstimator,
    auto_layout,
    kernel_names,
    resolve_kernel,
    tile_kernel,
)
from ._graph import spanning_tree_message
from ._io import check_regular_or_absent
from ._limits import KEEP_MAX as KEEP_MAX
from ._limits import PATHS_MAX as PATHS_MAX
from ._limits import SIMULATE_CHUNK_MAX as CHUNK_MAX
from ._network.base import AbstractNetworkModel, check_concrete_model, check_drawable
from ._overflow import check_model_state_fits
from ._schedule import Schedule, as_schedule
from ._simulation_result import SimulationResult
from ._tail import with_tail
from ._validate import check_float_dtype, check_int, check_vector
from ._version import __version__

X_INITS = ("fixed", "normal", "uniform")
ESTIMATORS = ("plain", "guided", "auto")
EXACT = ("auto", "on", "off")
#: Largest work per default chunk, in path-steps times (nodes + edges): a chunk is the
#: unit of progress, checkpoints and host memory (its per-step block statistics), so long
#: horizons and large graphs get chunks of fewer paths.
CHUNK_WORK = 2**31


def default_chunk(steps: int, model) -> int:
    """The default chunk size (paths) for `steps` steps of `model`."""
    per_path = max(steps, 1) * (model.graph.n + model.graph.num_edges)
    return max(1, min(CHUNK_MAX, CHUNK_WORK // per_path))


def _version() -> str:
    return __version__


@dataclasses.dataclass(frozen=True)
class _Args:
    """The validated arguments of one `simulate` call."""

    schedule: Schedule
    x0: np.ndarray  # (N,) float64; zeros for random initial states
    paths: int
    steps: int
    seed: int
    key_words: np.ndarray
    dtype: np.dtype
    eps: float
    keep: int
    x_init: str
    estimator: str
    exact: str
    rng: AbstractGenerator | None  # None: "auto", resolved with the estimator (_make_estimator)
    chunk_size: int | None
    kernel: str  # "auto", "native" or "xla", as asked


# ------------------------------------------------------------------------------- validation
def _check_args(
    model, schedule, x0, *, paths, steps, seed, estimator, exact, x_init, chunk_size, dtype, eps,
    keep_paths, checkpoint, rng, on_chunk, kernel="auto",
) -> _Args:  # fmt: skip
    """Every check of `simulate`'s arguments, before any heavy work (`InputError`)."""
    check_concrete_model(model, "simulate()")
    check_program_size(model, "simulate()")
    if not isinstance(schedule, Schedule):
        try:
            schedule = as_schedule(schedule)
        except InputError:
            raise
        except Exception:
            raise InputError(
                f"schedule must be a Schedule or positive sampling interval(s), got {schedule!r}"
            ) from None
    paths = check_int("paths", paths, 1, PATHS_MAX)
    steps = check_int("steps", steps, 1, 2**31)
    key_words = seed_key_words(seed)
    dt = check_float_dtype(dtype)
    if estimator not in ESTIMATORS:
        raise InputError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {estimator!r}")
    if exact not in EXACT:
        raise InputError(f"exact must be one of {', '.join(EXACT)}, got {exact!r}")
    if x_init not in X_INITS:
        raise InputError(f"x_init must be one of {', '.join(X_INITS)}, got {x_init!r}")
    if not isinstance(kernel, str) or kernel not in kernel_names():
        raise InputError(f"kernel must be one of {', '.join(kernel_names())}, got {kernel!r}")
    n = model.graph.n
    if x_init == "fixed":
        if x0 is None:
            raise InputError(f"x0 (initial state, shape ({n},)) is required when x_init='fixed'")
        x0a = np.asarray(check_vector("x0", x0, n), dtype=np.float64)  # names x0 on bad input
        if np.any(np.abs(x0a) > np.finfo(dt).max):
            raise InputError(f"x0 must be finite in the state dtype {dt.name} (it overflows)")
    else:
        if x0 is not None:
            raise InputError(
                f"x0 must be None when x_init={x_init!r} (the states are drawn per path)"
            )
        x0a = np.zeros(n)
    if (
        isinstance(eps, bool)
        or not isinstance(eps, (int, float, np.floating, np.integer))
        or not math.isfinite(float(eps))
        or eps < 0
    ):
        raise InputError(f"eps must be a finite number >= 0, got {eps!r}")
    keep = check_int("keep_paths", keep_paths, 0, min(KEEP_MAX, paths))
    gen = None if isinstance(rng, str) and rng == "auto" else as_generator(rng, allow_auto=True)
    if chunk_size is not None:
        chunk_size = check_int("chunk_size", chunk_size, 1)
    if checkpoint is not None and not isinstance(checkpoint, (str, os.PathLike)):
        raise InputError(f"checkpoint must be a file path or None, got {checkpoint!r}")
    if checkpoint is not None:  # a FIFO would block the read-back, a device fail it
        check_regular_or_absent(checkpoint, "checkpoint")
    if on_chunk is not None and not callable(on_chunk):
        raise InputError("on_chunk must be callable or None")
    check_drawable(model)
    eff = np.asarray(schedule.effective(), np.float64)  # weights, tau, x0 and X^2 fit the dtype
    check_model_state_fits(
        model, eff, dt, x0=x0a if x_init == "fixed" else None, x_init=x_init,
        squares="float64", fourth_powers=True, underflow=True,
    )  # fmt: skip
    return _Args(
        schedule, x0a, paths, steps, int(seed), key_words, dt, float(eps), keep, x_init,
        estimator, exact, gen, chunk_size, kernel,
    )  # fmt: skip


# ------------------------------------------------------------------------- estimator choice
def _make_estimator(model, a: _Args) -> tuple[AbstractEstimator, str, list[str], _Args]:
    """The estimator of this run: `(estimator, its name, notes for the result's warnings, the
    arguments with the generator resolved)`.

    This is the one place where `estimator=`, `exact=`, `rng="auto"` and `kernel=` are
    interpreted (a tile kernel runs the plain estimator only; `resolve_kernel`)."""

    guided, name, notes, _ = choose(
        model, a.schedule, a.steps, estimator=a.estimator, exact=a.exact, x_init=a.x_init,
        x0=a.x0, eps=a.eps, dtype=a.dtype, keep=a.keep,
    )  # fmt: skip
    if a.rng is None:
        a = dataclasses.replace(a, rng=as_generator(auto_generator(model, name)))
    kernel = resolve_kernel(a.kernel, model, a.dtype, a.rng)  # kernel="native" may refuse
    if guided is not None and a.kernel not in ("auto", "xla"):
        # a tile kernel runs the plain estimator only: a named one with the guided is a conflict
        raise InputError(
            f"kernel={a.kernel!r} runs the plain estimator only, and this run is guided "
            f"(estimator={a.estimator!r}); use estimator='plain' with it, or kernel='auto'"
        )
    if guided is not None:
        return guided, name, notes, a
    with jax.enable_x64(True):
        taus = jnp.asarray(a.schedule.step_sizes(a.steps), a.dtype)
        est = PlainEstimator(
            model=model,
            x0=jnp.asarray(a.x0, a.dtype),
            step_sizes=taus,
            x_init=a.x_init,
            dtype=a.dtype,
            eps=a.eps,
            keep=a.keep,
            kernel=kernel,
            tables=model.draw_tables(),
            # a tile kernel runs in the layout's tiles, its initial states and trajectories
            # (keep_paths) come from the XLA program in that layout: the result records it
            layout=auto_layout(model),
        )
    return est, name, notes, a


def auto_generator(model, estimator: str) -> str:
    """The generator `rng="auto"` takes for `estimator` (`"plain"` or `"guided"`) on `model`:
    `"xoshiro128++"` for the plain estimator where it runs fastest, i.e. where a compiled tile
    kernel covers the run (the native kernel: `IIDModel` / `MarkovModel` of any size it takes;
    `TILE_KERNELS`) and where the program
    takes the array layout (models with array draws and more edges: there the generator's
    words decide the speed, and xoshiro128++ costs a fraction of Threefry's operations);
    `"threefry2x32-20"` otherwise (other models; for the guided estimator
    `guided_generator` says which). It depends on the model
    and the estimator only, not on whether the native kernel is built here, so a seed gives the
    same numbers (to rounding) on every machine."""

    if estimator != "plain":
        return guided_generator(model)
    xo = GENERATORS["xoshiro128++"]
    covered = any(
        k.auto and k.unsupported_reason(model, jnp.float32, xo) is None
        for k in TILE_KERNELS.values()
    )
    if covered or auto_layout(model) == "arrays":
        return "xoshiro128++"
    return "threefry2x32-20"


def _make_result(model, a: _Args, est, out, metadata: dict, notes) -> SimulationResult:
    """The result of the run: the estimator's statistics, then the self-check against the exact
    moments (`jaxcons._selfcheck.attach`). The other place where `estimator=`/`exact=` act."""

    if isinstance(est, GuidedEstimator):
        res = guided_result(out.result, a.paths, metadata, notes, est.m)
    else:
        res = SimulationResult.from_moments(out.result, a.paths, metadata, out.extra, notes)
    return _selfcheck.attach(res, model, a.schedule, x_init=a.x_init, x0=a.x0, exact=a.exact)


def _check_budget(model, a: _Args, est, plan: Plan, progress: bool) -> None:
    """Memory before the work (an error that says what is needed), and a one-line projection
    on stderr for a run planned to be long (with `progress`)."""
    needed = budget.run_bytes(
        model,
        tile=plan.tile,
        devices=len(plan.devices),
        chunk=plan.slots * plan.tile * len(plan.devices),  # the program's output buffers
        steps=a.steps,
        columns=max(len(est.columns()), 1),
    )
    if a.keep:
        needed += (a.steps + 1) * model.graph.n * a.keep * 8
    budget.check_memory(needed, "simulate()")
    if progress and jax.process_index() == 0:
        line, secs = budget.projection(
            model,
            paths=a.paths,
            steps=a.steps,
            devices=len(plan.devices),
            tile=plan.tile,
            layout=getattr(est, "layout", "rows"),
            what="simulate()",
            needed=needed,
        )
        budget.announce(line, secs)


# ------------------------------------------------------------------------ fingerprint, metadata
def _describe(model, a: _Args, plan: Plan, name: str, est) -> tuple[dict, dict]:
    """`(fingerprint, metadata)`: what a checkpoint must match, and what the result records.
    The kernel is in both: the native kernel and the XLA program agree to rounding, not bit
    for bit, so a run never mixes them."""
    kernel = getattr(est, "kernel", "xla")
    graph = {
        "n": model.graph.n,
        "edges": [list(e) for e in model.graph.edges],
        "weights": np.asarray(model.graph.weights, np.float64).tolist(),
    }
    x0 = a.x0.tolist() if a.x_init == "fixed" else None
    fp = {
        "model": model.describe(),
        "graph": graph,
        "schedule": a.schedule.describe(),
        "x0": x0,
        "x_init": a.x_init,
        "paths": a.paths,
        "steps": a.steps,
        "seed": a.seed,
        "dtype": a.dtype.name,
        "eps": a.eps,
        "keep_paths": a.keep,
        "rng": a.rng.name,
        "estimator": name,
        "block": BLOCK,
        "kernel": kernel,
        "layout": getattr(est, "layout", "rows"),
        # the options can move a state's last bit (`COMPILER_OPTIONS`); the native kernel's
        # tiles run no XLA program
        "xla_options": program_options(est) if kernel == "xla" else None,
    }
    metadata = {
        "seed": a.seed,
        "model": fp["model"],
        "graph": graph,
        "schedule": fp["schedule"],
        "paths": a.paths,
        "steps": a.steps,
        "dtype": a.dtype.name,
        "chunk_size": plan.chunk,
        "tile": plan.tile,
        "block": BLOCK,
        "devices": len(plan.devices),
        "device_kind": plan.devices[0].platform,
        "init": a.x_init,
        "x0": x0,
        "eps": a.eps,
        "keep_paths": a.keep,
        "estimator": name,
        "rng": a.rng.name,
        "prng": getattr(
            a.rng,
            "description",
            f"{a.rng.name} (counter-based; key=(seed hi, seed lo), counter=(path, step/word))",
        ),
        "draw_group": getattr(model, "draw_group", 1),
        "kernel": tile_kernel(kernel).describe(),
        "kernel_status": tile_kernel(kernel).record(),
        "layout": fp["layout"],
        "xla_options": fp["xla_options"],
        "edge_order": [list(e) for e in model.graph.edges],
        "library": "jaxcons",
        "version": _version(),
        "statistics": "float64 (per-block pairwise trees, blocks merged "
        "in index order on the host)",
    }
    return fp, metadata


# ------------------------------------------------------------------------------------ driver
def simulate(
    model: AbstractNetworkModel,
    schedule: Schedule | float | Sequence[float],
    x0=None,
    *,
    paths: int,
    steps: int,
    seed: int = 0,
    estimator: str = "auto",
    exact: str = "auto",
    x_init: str = "fixed",
    chunk_size: int | None = None,
    dtype=jnp.float32,
    eps: float = 1e-6,
    keep_paths: int = 0,
    progress: bool = True,
    checkpoint: str | os.PathLike | None = None,
    devices: Sequence | None = None,
    rng: str = "auto",
    on_chunk: Callable[[int, int], None] | None = None,
    kernel: str = "auto",
) -> SimulationResult:
    """Monte Carlo estimates of `E[X(k)]`, `E[X(k)^2]`, `E||d(k)||^2` for `k = 0..steps`.

    Runs `x(k+1) = (I - s_k L(k)) x(k)` (exact-copy form, see `jaxcons._kernels.consensus_step`)
    for `paths` independent paths, in chunks, and returns streaming statistics accumulated in
    float64 whatever the state dtype.

    **Arguments:**

    - `model`: a network model (`IIDModel`, `MarkovModel`; concrete, not traced).
    - `schedule`: a `Schedule`, or a sampling interval / periodic sequence of them.
    - `x0`: shape `(N,)` initial state for `x_init="fixed"`; must be `None` for random ones.
    - `paths`: number of paths, in `[1, 2^31]`. `steps`: number of steps, `>= 1`.
    - `seed`: integer in `[0, 2^64)`. Same seed, same numbers, for any chunk size and devices.
    - `estimator`: `"plain"`, `"guided"` or `"auto"`; `exact`: `"auto"`, `"on"` or `"off"`
      (the exact `E||d(k)||^2` column).
    - `x_init`: `"fixed"` (`x0`), `"normal"` (i.i.d. N(0,1) entries) or `"uniform"` (U(0,1)).
    - `chunk_size`: paths per device call (all devices together); capped at `paths` and
      rounded up to a multiple of the tile size times the number of devices. Default: at most
      `2^20`, and at most `2^31` path-steps times (nodes + edges) (`default_chunk`); every
      chunk but the last is full. Affects only memory, speed and the granularity of progress
      and checkpoints, never the numbers.
    - `dtype`: state dtype, `jnp.float32` (default) or `jnp.float64` (works without the global
      x64 flag: the kernels run in a scoped `jax.enable_x64(True)`).
    - `eps`: threshold of `frac_below_eps` (`X(k) <= eps`), finite and `>= 0`; raised to
      1024 units of the state dtype's last place at the states' magnitude (`max |x0|`; 8 for
      normal, 1 for uniform initial states) where it is smaller (`metadata["eps"]` is the one
      used, `"eps_requested"` the argument), so that kernels and dtypes cannot move the answer
      beyond its standard error.
    - `keep_paths`: keep the full trajectories of paths `0..keep_paths-1` (at most 1024).
    - `progress`: a tqdm bar over the paths (stderr).
    - `checkpoint`: a file; written atomically after every chunk; if it exists, the run resumes
      from it (and a finished one returns at once). A checkpoint made with other parameters is
      refused with `CheckpointError`.
    - `devices`: the devices to spread the paths over (default `jax.devices()`).
    - `rng`: the generator. `"auto"` (default): `"xoshiro128++"` for the plain estimator on the
      graphs the native kernel or the XLA program's array layout covers (`IIDModel` /
      `MarkovModel`; there it is the fastest), `"threefry2x32-20"` for the guided estimator and
      everywhere else; the
      choice depends on the model and the estimator only, so a seed gives the same numbers on
      every machine, with or without the native kernel. By name:
      `"threefry2x32-20"` (counter-based, JAX's and Random123's default), `"threefry2x32-13"`
      (faster; smaller safety margin), `"xoshiro128++"` (a per-path stream seeded from the
      seed and the path's global index, with the same invariances; the XLA program runs it
      slower than Threefry) and `"philox4x32-10"` (no faster on a CPU). Different generators
      give different (equally valid) paths for the same seed; `metadata["rng"]` records the
      one that ran.
    - `on_chunk`: called as `on_chunk(paths_done, paths)` after each chunk is merged and
      checkpointed (raise from it to stop the run; the checkpoint stays consistent).
    - `kernel`: how the plain estimator's tiles run: `"native"` (the compiled CPU kernel built
      with the package, `jaxcons.native_status()`), `"xla"` (the `lax.scan` program) or `"auto"`
      (default: native when it is built, covers the run (`IIDModel` / `MarkovModel` of any
      size up to 2^24 nodes and 2^26 edges, a Threefry or xoshiro128++ generator) and the
      processor has AVX-512 or AVX2, where it is faster; else the XLA program on the same
      paths). Both give the same statistics to rounding (float32 states:
      relative differences of about `1e-6`), each bitwise reproducible by itself; the result's
      `metadata["kernel"]` says which ran, and a checkpoint is resumed only by the same kernel.
      A guided run has no tile kernel: `kernel="native"` with a guided run (asked for or
      chosen by `estimator="auto"`) is refused; `"auto"` and `"xla"` run it.

    **Returns:** a `SimulationResult`.

    **Raises:** `InputError` (with the argument name and allowed range) on bad input, before any
    heavy work. Warns (`UserWarning`) when the graph has no directed spanning tree.

    >>> import jaxcons as jc
    >>> r = jc.simulate(jc.IIDModel(jc.paper4(), 0.5), 1.0, [5, 2, 1, 1], paths=1000, steps=3,
    ...                 progress=False)
    >>> float(r.mean_X2[0])
    16.0
    """
    a = _check_args(
        model, schedule, x0, paths=paths, steps=steps, seed=seed, estimator=estimator,
        exact=exact, x_init=x_init, chunk_size=chunk_size, dtype=dtype, eps=eps,
        keep_paths=keep_paths, checkpoint=checkpoint, rng=rng, on_chunk=on_chunk, kernel=kernel,
    )  # fmt: skip
    # the threshold of frac_below_eps, never below the state dtype's resolution (_estimate)
    a = dataclasses.replace(a, eps=effective_eps(a.eps, a.dtype, a.x_init, a.x0))
    # the host-side memory first (it grows with the steps), before the estimator's arrays
    budget.check_memory(
        budget.run_bytes(
            model, tile=0, devices=0, chunk=min(a.paths, default_chunk(a.steps, model)),
            steps=a.steps, columns=8,
        ),
        "simulate()",
    )  # fmt: skip
    notes = []
    msg = spanning_tree_message(model.graph, "simulate()")
    if msg is not None:
        msg = f"simulating without assumption (A1): {msg}"
        warnings.warn(msg, UserWarning, stacklevel=2)
        notes.append(msg)
    est, name, est_notes, a = _make_estimator(model, a)
    est = with_tail(est, a.paths)  # the tail diagnostic's plan (a function of paths only)
    notes.extend(est_notes)
    plan = make_plan(est, a.paths, devices, a.chunk_size, chunk_max=default_chunk(a.steps, model))
    _check_budget(model, a, est, plan, progress)
    fp, metadata = _describe(model, a, plan, name, est)
    metadata["eps_requested"] = float(eps)
    check_same_everywhere(json.dumps(fp, sort_keys=True))

    traj_fn = None
    if a.keep:
        keep_tile = 1 << max(BLOCK.bit_length() - 1, math.ceil(math.log2(a.keep)))

        def traj_fn():
            return trace(est, a.key_words, a.rng, a.paths, keep_tile)

    out = run(
        est,
        plan,
        a.key_words,
        a.rng,
        checkpoint=checkpoint,
        fingerprint=fp,
        extra=traj_fn,
        extra_shape=(a.steps + 1, model.graph.n, a.keep) if a.keep else None,
        progress=progress,
        desc="simulate",
        on_chunk=on_chunk,
    )
    return _make_result(model, a, est, out, metadata, notes)
