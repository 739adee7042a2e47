"""The chunked Monte Carlo driver: `simulate`.

Data path: model + schedule -> per-device kernel (tiles of paths, `lax.scan` over steps, block
statistics) -> host merge in block order (`_estimate.StreamingMoments`) -> `SimulationResult`.

**Devices.** The paths of a chunk are split over `devices` (default: all `jax.devices()`) with
`jax.shard_map`; every device runs the same per-tile program on its own contiguous range of global
path indices. Each block's statistics depend only on its paths, so the result is bitwise the same
for any number of devices. On a CPU, several host devices are how both cores get used: XLA runs
one device's `scan` on one thread. The library never changes the device count itself (that must
happen before JAX's backend starts: `jax.config.update("jax_num_cpu_devices", 2)` or
`XLA_FLAGS=--xla_force_host_platform_device_count=2`); the `jaxcons` command line does it
explicitly for its own process.
"""

from __future__ import annotations

import functools
import json
import math
import os
import warnings
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._distributed import broadcast_from_main, check_same_everywhere, fetch
from ._errors import InputError
from ._estimate import (
    BLOCK,
    CheckpointError,
    SimulationResult,
    StreamingMoments,
    load_checkpoint,
    save_checkpoint,
)
from ._kernels import (
    THREEFRY_ROUNDS,
    UNROLL_MAX_EDGES,
    block_partials,
    consensus_rows,
    consensus_step,
    edge_masks,
    finish_partials,
    initial_states,
    mask_rows,
    seed_key_words,
    step_values,
    unpack_masks,
)
from ._network.base import AbstractNetworkModel
from ._schedule import Schedule, as_schedule
from ._validate import check_concrete_model, check_float_dtype, check_int

_INITS = ("fixed", "normal", "uniform")
#: Largest tile (paths per inner `scan`) per device: large enough that XLA's per-operation
#: overhead is small against the work of a step, small enough that a step's working set (states,
#: edge masks, per-path values: 4N + 16 bytes a path and more) stays in a core's L2 cache.
#: Measured (2 devices): paper4 8192 ~ 16384 > 2048; cycle:32 8192 is 1.4x faster than 16384.
TILE_MAX = 8192
#: XLA options of the simulator's executables, set per compilation (`jax.jit(...,
#: compiler_options=...)`), never globally: 512-bit vectorisation where the CPU has AVX-512
#: (the Threefry rounds run about twice as fast as with XLA's default 256-bit preference) and
#: region-based copy elision (removes buffer copies of the scan's carried state). Dropped if the
#: installed XLA does not know them (`_compiler_options`).
COMPILER_OPTIONS = {
    "xla_cpu_prefer_vector_width": 512,
    "xla_cpu_copy_insertion_use_region_analysis": True,
}
#: Default largest chunk (paths per device call, all devices together).
CHUNK_MAX = 1 << 18
#: Most trajectories `keep_paths` may keep.
KEEP_MAX = 1024
#: Largest number of paths (global indices are uint32 with room for padding).
PATHS_MAX = 2**31


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def _version() -> str:
    from . import __version__

    return __version__


def prng_name(rounds: int) -> str:
    return (
        f"threefry2x32-{rounds} (counter-based; key=(seed hi, seed lo), counter=(path, step/edge))"
    )


# ------------------------------------------------------------------------------------ kernel
@functools.lru_cache(maxsize=1)
def _compiler_options() -> dict:
    """`COMPILER_OPTIONS` if this XLA accepts them (probed once on a trivial program), else `{}`."""
    try:
        jax.jit(lambda v: v + 1, compiler_options=COMPILER_OPTIONS).lower(np.float32(0)).compile()
    except Exception:  # noqa: BLE001 - an older or other XLA: run with its defaults
        return {}
    return dict(COMPILER_OPTIONS)


def _tile_run(
    model, key_words, idx, valid, taus, x0, *, steps, init, dtype, eps, rounds, block, keep
):
    """Simulate one tile of paths. Returns block statistics `(steps+1, nb, 10)` and, if `keep`,
    the states `(steps+1, N, keep)` of its first `keep` paths.

    One `scan` over the steps, software-pipelined so that every XLA fusion reads only carried
    (materialised) arrays and nothing expensive is evaluated twice (XLA's CPU fusions have one
    output each and duplicate cheap producers into every consumer). Iteration `k` carries
    `x(k)`, the packed edge draws `b(k)` (`edge_masks`) and the per-path values of `x(k)`
    (`step_values`), and produces: the block partial sums of step `k` (`block_partials`),
    `x(k+1)` (`consensus_step`), the draws `b(k+1)` and the values of `x(k+1)`. The lanes of the
    partial sums are joined once per tile (`finish_partials`)."""
    graph = model.graph
    e = graph.num_edges
    x = initial_states(key_words, idx, graph.n, init, x0, dtype, rounds)
    unrolled = e <= UNROLL_MAX_EDGES
    if unrolled:  # one array per node: one vectorised loop per node (`consensus_rows`)
        x = tuple(x[i] for i in range(graph.n))

    def step(carry, k_s):
        x, masks, vals = carry
        k, s = k_s
        parts = block_partials(*vals, eps, block)
        if unrolled:
            xn = consensus_rows(graph, x, mask_rows(masks, e), s)
        else:
            xn = consensus_step(graph, x, unpack_masks(masks, e), s)
        nxt = edge_masks(model, key_words, idx, k + jnp.uint32(1), masks, rounds)
        out = (parts, jnp.stack(x)[:, :keep]) if keep else parts
        return (xn, nxt, step_values(xn, valid)), out

    carry0 = (
        x,
        edge_masks(model, key_words, idx, jnp.uint32(0), None, rounds),
        step_values(x, valid),
    )
    ks = jnp.arange(steps, dtype=jnp.uint32)
    (x_end, _, vals), outs = jax.lax.scan(step, carry0, (ks, taus))
    parts, traj = outs if keep else (outs, None)
    last = block_partials(*vals, eps, block)
    stats = finish_partials(
        tuple(jnp.concatenate([p, q[None]]) for p, q in zip(parts, last, strict=True))
    )
    if keep:
        traj = jnp.concatenate([traj, jnp.stack(x_end)[None, :, :keep]], axis=0)
        return stats, traj
    return stats


def _device_run(model, key_words, start, n_paths, taus, x0, *, per_dev, tile, **kw):
    """All tiles of one device's share: `start` (shape `(1,)`) is its first global path index.

    The tiles run in a `fori_loop` whose trip count is a run-time value, so XLA never sees a
    trip count of 1 (it would inline that loop's body and might fuse it differently): every
    device, chunk and tile count runs the same compiled tile program."""
    ntiles = per_dev // tile
    offs = jnp.arange(tile, dtype=jnp.uint32)
    nbt = tile // kw["block"]
    trips = jnp.where(jnp.asarray(n_paths) > 0, ntiles, 0).astype(jnp.int32)

    def one(t, out):
        idx = start[0] + t.astype(jnp.uint32) * jnp.uint32(tile) + offs
        st = _tile_run(model, key_words, idx, idx < n_paths, taus, x0, keep=0, **kw)
        return jax.lax.dynamic_update_index_in_dim(out, st, t, 0)

    out = jnp.zeros((ntiles, kw["steps"] + 1, nbt, 10), jnp.float64)
    stats = jax.lax.fori_loop(jnp.int32(0), trips, one, out)  # (ntiles, steps+1, nbt, C)
    stats = jnp.moveaxis(stats, 0, 1)
    return stats.reshape(stats.shape[0], -1, stats.shape[-1])


@functools.lru_cache(maxsize=32)
def _runner(devices: tuple, per_dev: int, tile: int, cfg: tuple):
    """A jitted `(model, key, starts (D,), n_paths, taus, x0) -> stats (steps+1, nb, C)`."""
    kw = dict(cfg)
    fn = functools.partial(_device_run, per_dev=per_dev, tile=tile, **kw)
    mesh = jax.sharding.Mesh(np.array(devices), ("paths",))
    P = jax.sharding.PartitionSpec
    sm = jax.shard_map(
        fn,
        mesh=mesh,
        in_specs=(P(), P(), P("paths"), P(), P(), P()),
        out_specs=P(None, "paths", None),
        check_vma=False,
    )
    return jax.jit(sm, compiler_options=_compiler_options())


@functools.lru_cache(maxsize=8)
def _traj_runner(keep_tile: int, keep: int, cfg: tuple):
    kw = dict(cfg)

    def fn(model, key_words, n_paths, taus, x0):
        idx = jnp.arange(keep_tile, dtype=jnp.uint32)
        return _tile_run(model, key_words, idx, idx < n_paths, taus, x0, keep=keep, **kw)[1]

    return jax.jit(fn, compiler_options=_compiler_options())


# ---------------------------------------------------------------------------------- checks
def _fingerprint(model, schedule, x0, paths, steps, seed, dtype, eps, init, keep, rounds) -> dict:
    return {
        "model": model.describe(),
        "graph": {
            "n": model.graph.n,
            "edges": [list(e) for e in model.graph.edges],
            "weights": np.asarray(model.graph.weights, np.float64).tolist(),
        },
        "schedule": schedule.describe(),
        "x0": None if x0 is None else np.asarray(x0, np.float64).tolist(),
        "init": init,
        "paths": paths,
        "steps": steps,
        "seed": seed,
        "dtype": jnp.dtype(dtype).name,
        "eps": float(eps),
        "keep_paths": keep,
        "prng_rounds": rounds,
        "block": BLOCK,
    }


def _load_checkpoint_everywhere(checkpoint, fp, acc, keep, n, main):
    """Process 0 reads the checkpoint; every process gets its content (the same bits)."""
    import jax

    loaded, err = None, ""
    if main:
        try:
            loaded = load_checkpoint(checkpoint, fp)
        except CheckpointError as exc:
            if jax.process_count() == 1:
                raise
            err = str(exc)
    if jax.process_count() == 1:
        return loaded if loaded is not None else (acc, None)
    steps = acc.n.shape[0] - 1
    has = np.array([0 if loaded is None else 1, 1 if err else 0], np.int32)
    arrays = (loaded[0] if loaded is not None else acc).arrays()
    traj = (
        loaded[1]
        if loaded is not None and loaded[1] is not None
        else np.zeros((steps + 1, n, keep))
    )
    with jax.enable_x64(True):
        has, arrays, traj = broadcast_from_main((has, arrays, traj))
    if int(has[1]):
        raise CheckpointError(
            f"process 0 could not resume from checkpoint {checkpoint!r}: {err}"
            if main
            else f"process 0 could not resume from checkpoint {checkpoint!r}"
        )
    if not int(has[0]):
        return acc, None
    return StreamingMoments.from_arrays(arrays), (np.asarray(traj) if keep else None)


# ------------------------------------------------------------------------------------ driver
def simulate(
    model: AbstractNetworkModel,
    schedule: Schedule | float | Sequence[float],
    x0=None,
    *,
    paths: int,
    steps: int,
    seed: int = 0,
    chunk_size: int | None = None,
    dtype=jnp.float32,
    eps: float = 1e-6,
    keep_paths: int = 0,
    init: str = "fixed",
    progress: bool = True,
    checkpoint: str | os.PathLike | None = None,
    devices: Sequence | None = None,
    rounds: int = 20,
    on_chunk: Callable[[int, int], None] | None = None,
) -> SimulationResult:
    """Monte Carlo estimates of `E[X(k)]`, `E[X(k)^2]`, `E||d(k)||^2` for `k = 0..steps`.

    Runs `x(k+1) = (I - s_k L(k)) x(k)` (exact-copy form, see `jaxcons._kernels.consensus_step`)
    for `paths` independent paths, in chunks, and returns streaming statistics accumulated in
    float64 whatever the state dtype.

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` (concrete, not traced).
    - `schedule`: a `Schedule`, or a sampling interval / periodic sequence of them.
    - `x0`: shape `(N,)` initial state for `init="fixed"`; must be `None` for random inits.
    - `paths`: number of paths, in `[1, 2^31]`. `steps`: number of steps, `>= 1`.
    - `seed`: integer in `[0, 2^64)`. Same seed, same numbers, for any chunk size and devices.
    - `chunk_size`: paths per device call (all devices together); rounded up to a multiple of the
      tile size times the number of devices. Default: at most `2^18`, spread evenly. Affects only
      memory and speed, never the numbers.
    - `dtype`: state dtype, `jnp.float32` (default) or `jnp.float64` (works without the global
      x64 flag: the kernels run in a scoped `jax.enable_x64(True)`).
    - `eps`: threshold of `frac_below_eps` (`X(k) <= eps`), finite and `>= 0`.
    - `keep_paths`: keep the full trajectories of paths `0..keep_paths-1` (at most 1024).
    - `init`: `"fixed"` (`x0`), `"normal"` (i.i.d. N(0,1) entries) or `"uniform"` (U(0,1)).
    - `progress`: a tqdm bar over the chunks (stderr).
    - `checkpoint`: a file; written atomically after every chunk; if it exists, the run resumes
      from it (and a finished one returns at once). A checkpoint made with other parameters is
      refused with `CheckpointError`.
    - `devices`: the devices to spread the paths over (default `jax.devices()`).
    - `rounds`: Threefry rounds, 20 (default) or 13 (faster; smaller safety margin).
    - `on_chunk`: called as `on_chunk(paths_done, paths)` after each chunk is merged and
      checkpointed (raise from it to stop the run; the checkpoint stays consistent).

    **Returns:** a `SimulationResult`.

    **Raises:** `InputError` (with the argument name and allowed range) on bad input, before any
    heavy work. Warns (`UserWarning`) when the graph has no directed spanning tree.

    >>> import jaxcons as jc
    >>> r = jc.simulate(jc.IIDModel(jc.paper4(), 0.5), 1.0, [5, 2, 1, 1], paths=1000, steps=3,
    ...                 progress=False)
    >>> r.mean_X2[0]
    16.0
    """
    check_concrete_model(model, "simulate()")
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
    seed = int(seed)
    dt = check_float_dtype(dtype)
    if init not in _INITS:
        raise InputError(f"init must be one of {', '.join(_INITS)}, got {init!r}")
    n = model.graph.n
    if init == "fixed":
        if x0 is None:
            raise InputError(f"x0 (initial state, shape ({n},)) is required when init='fixed'")
        x0a = np.asarray(x0, dtype=np.float64)
        if x0a.shape != (n,):
            raise InputError(f"x0 must have shape ({n},) (one value per node), got {x0a.shape}")
        if not np.all(np.isfinite(x0a)):
            raise InputError("x0 must be finite")
    else:
        if x0 is not None:
            raise InputError(f"x0 must be None when init={init!r} (the states are drawn per path)")
        x0a = np.zeros(n)
    if (
        isinstance(eps, bool)
        or not isinstance(eps, (int, float, np.floating, np.integer))
        or not math.isfinite(float(eps))
        or eps < 0
    ):
        raise InputError(f"eps must be a finite number >= 0, got {eps!r}")
    eps = float(eps)
    keep = check_int("keep_paths", keep_paths, 0, min(KEEP_MAX, paths))
    if rounds not in THREEFRY_ROUNDS:
        raise InputError(f"rounds must be one of {THREEFRY_ROUNDS}, got {rounds!r}")
    devs = tuple(jax.devices() if devices is None else devices)
    if not devs:
        raise InputError("devices must not be empty")
    d = len(devs)
    if chunk_size is not None:
        chunk_size = check_int("chunk_size", chunk_size, 1)
    if checkpoint is not None and not isinstance(checkpoint, (str, os.PathLike)):
        raise InputError(f"checkpoint must be a file path or None, got {checkpoint!r}")
    if on_chunk is not None and not callable(on_chunk):
        raise InputError("on_chunk must be callable or None")

    extra_warnings = []
    info = model.graph.spanning_tree()
    if not info.has_spanning_tree:
        msg = f"simulating without assumption (A1): {info.message()}"
        warnings.warn(msg, UserWarning, stacklevel=2)
        extra_warnings.append(msg)

    # ------------------------------------------------------------------------ chunk geometry
    total_blocks = -(-paths // BLOCK)
    per_dev_paths = -(-paths // d)
    tile = min(
        TILE_MAX, 1 << max(BLOCK.bit_length() - 1, math.ceil(math.log2(max(per_dev_paths, 1))))
    )
    if chunk_size is None:
        nchunks = -(-paths // CHUNK_MAX)
        chunk_size = -(-paths // nchunks)
    per_dev = _ceil_div(_ceil_div(chunk_size, d), tile) * tile
    chunk = per_dev * d
    chunk_blocks = chunk // BLOCK

    fp = _fingerprint(
        model,
        schedule,
        None if init != "fixed" else x0a,
        paths,
        steps,
        seed,
        dt,
        eps,
        init,
        keep,
        rounds,
    )
    metadata = {
        "seed": seed,
        "model": model.describe(),
        "graph": fp["graph"],
        "schedule": schedule.describe(),
        "paths": paths,
        "steps": steps,
        "dtype": dt.name,
        "chunk_size": chunk,
        "tile": tile,
        "block": BLOCK,
        "devices": d,
        "device_kind": devs[0].platform,
        "init": init,
        "x0": fp["x0"],
        "eps": eps,
        "keep_paths": keep,
        "prng": prng_name(rounds),
        "library": "jaxcons",
        "version": _version(),
        "statistics": "float64 (per-block pairwise trees, blocks merged "
        "in index order on the host)",
    }

    # Several processes (jax.distributed): every process runs the same chunks over the global
    # devices; process 0 alone reads and writes the checkpoint and shows progress.
    main = jax.process_index() == 0
    check_same_everywhere(json.dumps(fp, sort_keys=True))
    acc = StreamingMoments.zeros(steps)
    traj = None
    if checkpoint is not None:
        acc, traj = _load_checkpoint_everywhere(checkpoint, fp, acc, keep, n, main)

    cfg = (
        ("steps", steps),
        ("init", init),
        ("dtype", dt),
        ("eps", eps),
        ("rounds", rounds),
        ("block", BLOCK),
    )
    with jax.enable_x64(True):
        taus = jnp.asarray(schedule.step_sizes(steps), dt)
        x0j = jnp.asarray(x0a, dt)
        kw = jnp.asarray(key_words, jnp.uint32)
        npj = jnp.asarray(paths, jnp.uint32)
        if keep and traj is None:
            keep_tile = 1 << max(BLOCK.bit_length() - 1, math.ceil(math.log2(keep)))
            traj = np.asarray(_traj_runner(keep_tile, keep, cfg)(model, kw, npj, taus, x0j))
            if checkpoint is not None and main:
                save_checkpoint(checkpoint, fp, acc, traj)
        run = _runner(devs, per_dev, tile, cfg)
        bar = None
        if progress and main:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=paths,
                initial=acc.paths_done,
                unit="path",
                unit_scale=True,
                desc="simulate",
                leave=False,
                dynamic_ncols=True,
            )
        try:

            def submit(first_block):
                starts = first_block * BLOCK + np.arange(d, dtype=np.int64) * per_dev
                return run(model, kw, jnp.asarray(starts, jnp.uint32), npj, taus, x0j)

            pending = None
            nxt = acc.blocks_done
            if nxt < total_blocks:
                pending = (nxt, submit(nxt))
                nxt += chunk_blocks
            while pending is not None:
                first, out = pending
                if nxt < total_blocks:  # dispatch the next chunk before merging this one
                    pending = (nxt, submit(nxt))
                    nxt += chunk_blocks
                else:
                    pending = None
                stats = fetch(out)  # gathers across processes when the devices span several
                nb = min(chunk_blocks, total_blocks - first)
                ids = first * BLOCK + np.arange(nb) * BLOCK
                valid = np.clip(paths - ids, 0, BLOCK)
                acc.merge_blocks(stats[:, :nb], valid)
                if checkpoint is not None and main:
                    save_checkpoint(checkpoint, fp, acc, traj)
                if bar is not None:
                    bar.update(int(valid.sum()))
                if on_chunk is not None:
                    on_chunk(acc.paths_done, paths)
        finally:
            if bar is not None:
                bar.close()
    return SimulationResult.from_moments(acc, paths, metadata, traj, extra_warnings)
