"""The path engine: geometry, the compiled per-device program, and the host loop over chunks.

Data path: estimator (`jaxcons._estimators`) -> per-tile program (`lax.scan` over the steps,
per-block reductions of the observed values) -> `fori_loop` over a device's tiles -> `shard_map`
over the devices (and processes) -> host loop over chunks (dispatch ahead, merge in block order,
checkpoint, progress) -> the estimator's accumulator, or per-path outputs in path order.

**Devices.** The paths of a chunk are split over `devices` (default: all `jax.devices()`, which
spans every process under `jax.distributed`); each device runs the same per-tile program on its
own contiguous range of global path indices. The library never changes the device count itself
(that must happen before JAX's backend starts: `jax.config.update("jax_num_cpu_devices", 2)` or
`XLA_FLAGS=--xla_force_host_platform_device_count=2`); the `jaxcons` command line does it for its
own process. On a CPU, several host devices are how several cores get used.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._checkpoint import load_checkpoint, save_checkpoint
from .._distributed import broadcast_from_main, fetch
from .._errors import CheckpointError, InputError
from .._estimators.base import BLOCK, AbstractEstimator, TileContext
from .budget import check_program_size as check_program_size
from .reduce import block_partials, join_lanes
from .rng import AbstractGenerator

#: XLA options of the engine's executables, set per compilation (`jax.jit(...,
#: compiler_options=...)`), never globally: 512-bit vectorisation where the CPU has AVX-512
#: (the Threefry rounds run about twice as fast as with XLA's default 256-bit preference) and
#: region-based copy elision (removes buffer copies of the scan's carried state). Dropped if the
#: installed XLA does not know them (`compiler_options`).
COMPILER_OPTIONS = {
    "xla_cpu_prefer_vector_width": 512,
    "xla_cpu_copy_insertion_use_region_analysis": True,
}


@functools.lru_cache(maxsize=1)
def compiler_options() -> dict:
    """`COMPILER_OPTIONS` if this XLA accepts them (probed once on a trivial program), else `{}`."""
    try:
        jax.jit(lambda v: v + 1, compiler_options=COMPILER_OPTIONS).lower(np.float32(0)).compile()
    except Exception:  # noqa: BLE001 - an older or other XLA: run with its defaults
        return {}
    return dict(COMPILER_OPTIONS)


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


# ------------------------------------------------------------------------------------ geometry
@dataclasses.dataclass(frozen=True)
class Plan:
    """How the paths are batched: `tile` paths per inner scan, `per_dev` per device and chunk,
    `chunk = per_dev * len(devices)` per device call. None of it changes any number."""

    paths: int
    devices: tuple
    tile: int
    per_dev: int

    @property
    def chunk(self) -> int:
        return self.per_dev * len(self.devices)

    @property
    def slots(self) -> int:
        """Tile slots per device of the compiled program: `per_dev // tile` rounded up to a
        power of two. The program runs as many of them as a device's share needs (a run-time
        trip count) and leaves the others empty, so runs whose chunks differ in size but round
        to the same slot count (nearby path counts, other chunk sizes) share one program, for
        at most twice the output buffer."""
        return 1 << (self.per_dev // self.tile - 1).bit_length()


def make_plan(
    est: AbstractEstimator,
    paths: int,
    devices: Sequence | None = None,
    chunk_size: int | None = None,
    chunk_max: int = 1 << 18,
) -> Plan:
    """The batching of `paths` paths over `devices` (default `jax.devices()`).

    The tile is the power of two nearest above `paths` (all devices together), clipped to
    `est.tile_bounds()`: it does not depend on the number of devices or processes, so every path
    runs in the same compiled tile program however the run is spread (an estimator whose
    reductions over nodes or modes XLA may order by the tile's shape, such as the guided one,
    stays bitwise invariant to the device count). `chunk_size` (paths per device call, all
    devices together; default `chunk_max`) is capped at `paths` and rounded up to a multiple of
    the tile size times the number of devices. Every chunk is full except the last; `run` gives
    each device a contiguous share of whole tiles, as even as possible, and skips tiles without
    a path, so the padding costs at most one tile per device over the whole run.
    """
    devs = tuple(jax.devices() if devices is None else devices)
    if not devs:
        raise InputError("devices must not be empty")
    d = len(devs)
    lo, hi = est.tile_bounds()
    tile = min(hi, max(lo, 1 << math.ceil(math.log2(max(paths, 1)))))
    if chunk_size is None:
        chunk_size = chunk_max
    chunk_size = min(chunk_size, paths)
    per_dev = _ceil_div(_ceil_div(chunk_size, d), tile) * tile
    return Plan(paths, devs, tile, per_dev)


# ----------------------------------------------------------------------------- tile program
def _scan_segments(est, ctx, carry, body):
    """Run `body` over every step, segment by segment (`est.segments()`), calling
    `est.end_period` / `est.end_segment`; returns the carry and the stacked per-step outputs."""
    xs_all = est.inputs()
    outs = []
    k0 = 0

    def sl(a, b):
        return jax.tree_util.tree_map(lambda v: v[a:b], xs_all)

    def periodic(c, inp):
        c, o = jax.lax.scan(body, c, inp)
        return (est.end_period(ctx, c[0]), c[1]), o

    for i, (length, period) in enumerate(est.segments()):
        if length == 0:
            continue
        if period <= 0:
            ks = jnp.uint32(k0) + jnp.arange(length, dtype=jnp.uint32)
            carry, o = jax.lax.scan(body, carry, (ks, sl(k0, k0 + length)))
            outs.append(o)
        else:
            nfull, rem = divmod(length, period)
            if nfull:
                ks = jnp.uint32(k0) + jnp.arange(nfull * period, dtype=jnp.uint32)
                inp = jax.tree_util.tree_map(
                    lambda v, sh=(nfull, period): v.reshape(sh + v.shape[1:]),
                    (ks, sl(k0, k0 + nfull * period)),
                )
                carry, o = jax.lax.scan(periodic, carry, inp)
                outs.append(
                    jax.tree_util.tree_map(
                        lambda v, n=nfull * period: v.reshape((n,) + v.shape[2:]), o
                    )
                )
            if rem:
                first = k0 + nfull * period
                ks = jnp.uint32(first) + jnp.arange(rem, dtype=jnp.uint32)
                carry, o = jax.lax.scan(body, carry, (ks, sl(first, first + rem)))
                carry = (est.end_period(ctx, carry[0]), carry[1])
                outs.append(o)
        carry = (est.end_segment(ctx, carry[0], i), carry[1])
        k0 += length
    return carry, outs


def tail_lanes(est: AbstractEstimator) -> int:
    """Entries per block of `est`'s `"top"` columns (`est.tail_lanes`, default 0: none)."""
    return int(getattr(est, "tail_lanes", 0) or 0)


def split_columns(est: AbstractEstimator) -> tuple[tuple, tuple]:
    """`(block columns, top columns)` of `est.columns()`: the `"sum"`/`"max"` columns reduced
    per block to one number, and the `"top"` columns, whose per-block output is the maxima of
    the block's `tail_lanes(est)` interleaved groups of paths (none when it is 0)."""
    cols = est.columns()
    top = tuple(c for c in cols if c.op == "top") if tail_lanes(est) else ()
    return tuple(c for c in cols if c.op != "top"), top


def lane_maxima(v, lanes: int, block: int = BLOCK):
    """The `"top"` reduction of one step: `v` shape `(..., T)` -> `(..., (T // block) lanes)`,
    entry `l` of block `b` the largest of the block's paths `l, l + lanes, l + 2 lanes, ...`
    (one reduction over the groups' axis, which XLA fuses into a single pass; a maximum does
    not depend on the order it is taken in, so any kernel computing it gives the same bits;
    the values hold no NaN, as a `"max"` column's)."""
    t = v.shape[-1]
    grouped = v.reshape(v.shape[:-1] + (t // block, block // lanes, lanes))
    return jnp.max(grouped, axis=-2).reshape(v.shape[:-1] + ((t // block) * lanes,))


def _loop_segments(est, ctx, state):
    """`"paths"` estimators: every step in one `fori_loop`, with `end_period` / `end_segment`
    under `lax.cond` where they are due (the calls of `_scan_segments`, in the same order). The
    segments' lengths and periods may be run-time values (0-d integer arrays of the
    estimator), so one compiled program serves every step count, and the step is in the
    program once, not once per segment and remainder."""
    segs = est.segments()
    xs_all = est.inputs()
    lengths = [jnp.asarray(n, jnp.int32) for n, _ in segs]
    periods = [jnp.asarray(p, jnp.int32) for _, p in segs]
    ends, total = [], jnp.int32(0)
    for n in lengths:
        total = total + n
        ends.append(total)
    starts = [jnp.int32(0)] + ends[:-1]

    def one(k, st):
        xs_k = None if xs_all is None else jax.tree_util.tree_map(lambda v: v[k], xs_all)
        st, _ = est.step(ctx, st, k.astype(jnp.uint32), xs_k)
        j = k + 1
        for a, b, p in zip(starts, ends, periods, strict=True):
            # after every `p` steps of the segment holding step k, and after its last step
            due = (k >= a) & (k < b) & (p > 0) & (((j - a) % jnp.maximum(p, 1) == 0) | (j == b))
            st = jax.lax.cond(due, lambda s: est.end_period(ctx, s), lambda s: s, st)
        for i, (n, b) in enumerate(zip(lengths, ends, strict=True)):
            st = jax.lax.cond(
                (n > 0) & (j == b), lambda s, i=i: est.end_segment(ctx, s, i), lambda s: s, st
            )
        return st

    return jax.lax.fori_loop(jnp.int32(0), total, one, state)


def tile_run(est: AbstractEstimator, ctx: TileContext, block: int = BLOCK):
    """One tile's `"blocks"` output (`tile_outputs`) without its `"top"` columns."""
    out = tile_outputs(est, ctx, block)
    return out[0] if isinstance(out, tuple) else out


def tile_outputs(est: AbstractEstimator, ctx: TileContext, block: int = BLOCK):
    """One tile through every step. `"blocks"`: shape `(C, K + 1, T // block)` float64, the
    block columns (`split_columns`) in order, and, if the estimator has `"top"` columns, the
    tuple `(blocks, tops)` with `tops` shape `(Ct, K + 1, (T // block) lanes)` (`lane_maxima`);
    `"paths"`: `est.final(ctx, state)`.

    The scan is software-pipelined: iteration `k` carries the state `k` and its compact
    observation, reduces that observation into the block partials of step `k` and takes the step
    (so every fusion reads carried, materialised arrays and nothing is evaluated twice); the
    lanes of the partials are joined once per tile."""
    blocks = est.output == "blocks"
    if blocks:
        fused = est.fused_blocks(ctx)
        if fused is not None:
            return fused
    if not blocks:
        return est.final(ctx, _loop_segments(est, ctx, est.init(ctx)[0]))
    bcols, tcols = split_columns(est)
    ops = tuple(c.op for c in bcols)
    names = tuple(c.name for c in bcols)
    lanes = tail_lanes(est)
    # the columns reduced together, one stacked array per op: each column still gets its own
    # pairwise tree (the same numbers), but the program holds one reduction and one stored
    # output per op instead of one per column (XLA compiles each into its own kernel)
    if est.stack_columns:
        groups = tuple(
            (op, tuple(c for c in range(len(ops)) if ops[c] == op)) for op in dict.fromkeys(ops)
        )
    else:
        groups = tuple((op, (c,)) for c, op in enumerate(ops))

    def reduce(obs):
        vals = est.observe(ctx, obs)
        stacked = tuple(
            jnp.stack([vals[names[c]] for c in cols]) if est.stack_columns else vals[names[cols[0]]]
            for _, cols in groups
        )
        parts = block_partials(stacked, tuple(op for op, _ in groups), block)
        tops = tuple(lane_maxima(vals[c.name], lanes, block) for c in tcols)
        return parts, tops

    def body(carry, inp):
        state, obs = carry
        k, x_k = inp
        part = reduce(obs)
        state, obs = est.step(ctx, state, k, x_k)
        return (state, obs), part

    (state, obs), outs = _scan_segments(est, ctx, est.init(ctx), body)
    last, last_tops = reduce(obs)
    parts = tuple(
        jnp.concatenate([o[0][g] for o in outs] + [last[g][None]]) for g in range(len(groups))
    )
    joined = join_lanes(parts, tuple(op for op, _ in groups))
    if not est.stack_columns:  # (K + 1, T // block) per column
        out = jnp.stack(joined)
    else:
        out = jnp.concatenate(joined, axis=1)  # (K + 1, columns, T // block)
        order = [c for _, cols in groups for c in cols]
        if order != sorted(order):  # columns of one op not next to each other: put them back
            out = out[:, np.argsort(order)]
        out = jnp.moveaxis(out, 1, 0)
    if not tcols:
        return out
    tops = jnp.stack(
        [jnp.concatenate([o[1][c] for o in outs] + [last_tops[c][None]]) for c in range(len(tcols))]
    )  # (Ct, K + 1, (T // block) lanes)
    return out, tops


def _device_run(dyn, key, start, count, n_paths, *, half, rng, slots, tile):
    """The tiles of one device's share: `start` (shape `(1,)`) is its first global path index,
    `count` (shape `(1,)`) how many of its `slots` tile slots to run (the others stay zero and
    are never read).

    The tiles run in a `fori_loop` whose trip count is a run-time value, so XLA never sees a
    trip count of 1 (it would inline that loop's body and might fuse it differently): every
    device, chunk and tile count runs the same compiled tile program."""
    est = eqx.combine(dyn, half.static)
    ntiles = slots
    offs = jnp.arange(tile, dtype=jnp.uint32)

    def run_tile(t):
        idx = start[0] + t.astype(jnp.uint32) * jnp.uint32(tile) + offs
        return tile_outputs(est, TileContext(key, idx, idx < n_paths, rng))

    shapes = _block_shape(est, tile)
    if shapes is None:  # "paths" output: its structure needs a trace
        shapes = jax.eval_shape(run_tile, jnp.int32(0))
    out = jax.tree_util.tree_map(lambda s: jnp.zeros((ntiles,) + s.shape, s.dtype), shapes)

    def one(t, out):
        res = run_tile(t)
        return jax.tree_util.tree_map(
            lambda o, r: jax.lax.dynamic_update_index_in_dim(o, r, t, 0), out, res
        )

    trips = jnp.clip(count[0], 0, ntiles).astype(jnp.int32)
    out = jax.lax.fori_loop(jnp.int32(0), trips, one, out)
    # tiles next to each other along the path axis (the last one)
    return jax.tree_util.tree_map(
        lambda o: jnp.moveaxis(o, 0, -2).reshape(o.shape[1:-1] + (ntiles * o.shape[-1],)), out
    )


@functools.lru_cache(maxsize=32)
def _runner(
    devices: tuple, slots: int, tile: int, rng, half, out_ndims: tuple, treedef, options: tuple
):
    """A jitted `(dyn, key, starts (D,), counts (D,), n_paths) -> outputs` over `devices` with
    shard_map."""
    fn = functools.partial(_device_run, half=half, rng=rng, slots=slots, tile=tile)
    mesh = jax.sharding.Mesh(np.array(devices), ("paths",))
    P = jax.sharding.PartitionSpec
    out_specs = jax.tree_util.tree_unflatten(
        treedef, [P(*([None] * (nd - 1)), "paths") for nd in out_ndims]
    )
    sm = jax.shard_map(
        fn,
        mesh=mesh,
        in_specs=(P(), P(), P("paths"), P("paths"), P()),
        out_specs=out_specs,
        check_vma=False,
    )
    return jax.jit(sm, compiler_options=dict(options))


class _StaticHalf:
    """The static half of an estimator (`eqx.partition`), hashable by its tree structure and
    non-array leaves: the compilation cache key."""

    def __init__(self, static):
        self.static = static
        leaves, treedef = jax.tree_util.tree_flatten(static)
        self._key = (treedef, tuple(leaves))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _StaticHalf) and self._key == other._key


def _compiled(est: AbstractEstimator, plan: Plan, rng: AbstractGenerator):
    """The compiled program for `est` under `plan`, and the estimator's array half."""
    est = est.program_view()
    dyn, static = eqx.partition(est, eqx.is_array)
    half = _StaticHalf(static)
    dyn_struct = jax.tree_util.tree_map(lambda v: jax.ShapeDtypeStruct(v.shape, v.dtype), dyn)
    leaves, treedef = jax.tree_util.tree_flatten(dyn_struct)
    # the columns key the cache too: the output's structure follows them (block and top)
    cols = tuple(est.columns()) if est.output == "blocks" else ()
    out_ndims, out_treedef = _out_structure(half, rng, plan.tile, tuple(leaves), treedef, cols)
    run = _runner(
        plan.devices, plan.slots, plan.tile, rng, half, out_ndims, out_treedef, _options(est)
    )
    return run, dyn


def _block_shape(est: AbstractEstimator, tile: int):
    """The shape of one tile's `"blocks"` output, `(C, K + 1, tile // BLOCK)` float64 (and the
    `"top"` columns' `(Ct, K + 1, (tile // BLOCK) lanes)`, see `tile_outputs`), known without
    tracing; `None` for `"paths"` estimators."""
    if est.output != "blocks":
        return None
    bcols, tcols = split_columns(est)
    k1 = est.num_steps() + 1
    blocks = jax.ShapeDtypeStruct((len(bcols), k1, tile // BLOCK), jnp.float64)
    if not tcols:
        return blocks
    lanes = tail_lanes(est)
    return blocks, jax.ShapeDtypeStruct((len(tcols), k1, (tile // BLOCK) * lanes), jnp.float64)


@functools.lru_cache(maxsize=64)
def _out_structure(half, rng, tile: int, dyn_leaves: tuple, dyn_treedef, columns: tuple = ()):
    """`(ndims, treedef)` of one tile's outputs (traced once per estimator structure, except
    for `"blocks"` estimators, whose output shape is known)."""
    dyn = jax.tree_util.tree_unflatten(dyn_treedef, list(dyn_leaves))
    known = _block_shape(eqx.combine(dyn, half.static), tile)
    if known is not None:
        leaves, treedef = jax.tree_util.tree_flatten(known)
        return tuple(len(s.shape) for s in leaves), treedef

    def probe(dyn):
        e = eqx.combine(dyn, half.static)
        idx = jnp.arange(tile, dtype=jnp.uint32)
        return tile_outputs(e, TileContext(jnp.zeros(2, jnp.uint32), idx, idx < 1, rng))

    leaves, treedef = jax.tree_util.tree_flatten(jax.eval_shape(probe, dyn))
    return tuple(len(s.shape) for s in leaves), treedef


def _options(est: AbstractEstimator) -> tuple:
    opts = est.xla_options()
    return tuple(sorted((compiler_options() if opts is None else opts).items()))


def program_options(est: AbstractEstimator) -> dict:
    """The XLA compiler options `est`'s programs are compiled with (sorted by name)."""
    return dict(_options(est))


# ---------------------------------------------------------------------------------- host loop
def shares(plan: Plan, first: int):
    """`(starts, counts, valid)` per device for the chunk whose first path is `first`: each
    device gets a contiguous run of whole tiles (`counts` of them, starting at global path
    `starts`), as even as possible in device order, covering exactly the tiles with a path;
    `valid` is the number of real paths in each share."""
    d = len(plan.devices)
    need = _ceil_div(min(plan.chunk, plan.paths - first), plan.tile)
    counts = np.array([need // d + (i < need % d) for i in range(d)], np.int64)
    starts = first + plan.tile * np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    valid = np.clip(np.minimum(counts * plan.tile, plan.paths - starts), 0, None)
    assert counts.max() <= plan.per_dev // plan.tile
    return starts, counts, valid


@dataclasses.dataclass
class RunOutput:
    """What `run` returns: the accumulator (`"blocks"`) or the per-path outputs (`"paths"`, a
    pytree of NumPy arrays, last axis = path), the extra checkpointed array, and `chunks_run`
    (device calls made by this call: a resumed run makes only the missing ones)."""

    result: object
    extra: np.ndarray | None
    chunks_run: int


def _load_everywhere(est, checkpoint, fingerprint, extra_shape):
    """Process 0 reads the checkpoint; every process gets its content (the same bits)."""
    main = jax.process_index() == 0
    loaded, err = None, ""
    if main:
        try:
            loaded = load_checkpoint(checkpoint, fingerprint, est.accumulator_from_arrays)
        except CheckpointError as exc:
            if jax.process_count() == 1:
                raise
            err = str(exc)
    if jax.process_count() == 1:
        return loaded
    fresh = est.accumulator()
    has = np.array([0 if loaded is None else 1, 1 if err else 0], np.int32)
    arrays = (loaded[0] if loaded is not None else fresh).arrays()
    extra = (
        loaded[1] if loaded is not None and loaded[1] is not None else np.zeros(extra_shape or (0,))
    )
    with jax.enable_x64(True):
        has, arrays, extra = broadcast_from_main((has, arrays, extra))
    if int(has[1]):
        raise CheckpointError(
            f"process 0 could not resume from checkpoint {checkpoint!r}: {err}"
            if main
            else f"process 0 could not resume from checkpoint {checkpoint!r}"
        )
    if not int(has[0]):
        return None
    return est.accumulator_from_arrays(arrays), (
        np.asarray(extra) if extra_shape is not None else None
    )


def run(
    est: AbstractEstimator,
    plan: Plan,
    key_words,
    rng: AbstractGenerator,
    *,
    checkpoint=None,
    fingerprint: dict | None = None,
    extra: Callable[[], np.ndarray] | None = None,
    extra_shape: tuple | None = None,
    progress: bool = False,
    desc: str = "paths",
    on_chunk: Callable[[int, int], None] | None = None,
) -> RunOutput:
    """Run `est` on `plan.paths` paths with the run key `key_words` (shape `(2,)` uint32).

    **Arguments:**

    - `checkpoint`, `fingerprint` (`"blocks"` only): a file written atomically after every chunk;
      if it exists (made with the same `fingerprint`) the run resumes from it.
    - `extra`: a callable computing an array saved with the checkpoint (computed once, before
      the chunks, unless the checkpoint has it), of shape `extra_shape`.
    - `progress`: a tqdm bar over the paths (stderr, process 0 only); `desc` its label.
    - `on_chunk`: called as `on_chunk(paths_done, paths)` after each chunk is merged and
      checkpointed (raise from it to stop the run; the checkpoint stays consistent).
    """
    paths = plan.paths
    blocks = est.output == "blocks"
    if checkpoint is not None and not blocks:
        raise InputError("checkpoints are only supported for per-step statistics")
    main = jax.process_index() == 0
    acc = est.accumulator() if blocks else None
    extra_val = None
    if checkpoint is not None:
        loaded = _load_everywhere(est, checkpoint, fingerprint, extra_shape)
        if loaded is not None:
            acc, extra_val = loaded
    chunks_run = 0
    with jax.enable_x64(True):
        if extra is not None and extra_val is None:
            extra_val = np.asarray(extra())
            if checkpoint is not None and main:
                save_checkpoint(checkpoint, fingerprint, acc, extra_val)
        run_fn, dyn = _compiled(est, plan, rng)
        # host arrays: the jitted program takes them as they are (a conversion on the device
        # would be a program of its own)
        kw = np.asarray(key_words, np.uint32)
        npj = np.uint32(paths)
        outputs = []
        bar = None
        first_path = acc.blocks_done * BLOCK if blocks else 0
        if progress and main:
            from tqdm.auto import tqdm

            bar = tqdm(
                total=paths,
                initial=acc.paths_done if blocks else 0,
                unit="path",
                unit_scale=True,
                desc=desc,
                leave=False,
                dynamic_ncols=True,
            )

        def submit(first):
            starts, counts, _ = shares(plan, first)
            return run_fn(
                dyn,
                kw,
                np.asarray(starts, np.uint32),
                np.asarray(counts, np.int32),
                npj,
            )

        def own(v, first, unit):
            """The real parts of the devices' shares (views, in path order) of an output whose
            last axis holds `slots * tile // unit` entries per device."""
            _, _, valid = shares(plan, first)
            per = plan.slots * plan.tile // unit
            parts = [
                v[..., i * per : i * per + _ceil_div(int(n), unit)] for i, n in enumerate(valid)
            ]
            return [p for p in parts if p.shape[-1]]

        def own_tops(v, first):
            """The `"top"` entries of the devices' shares: whole blocks (`tail_lanes` entries
            each) holding a real path, in path order, as `own` cuts the block columns."""
            _, _, valid = shares(plan, first)
            lanes = tail_lanes(est)
            per = plan.slots * plan.tile // BLOCK * lanes
            parts = [
                v[..., i * per : i * per + _ceil_div(int(n), BLOCK) * lanes]
                for i, n in enumerate(valid)
            ]
            return [p for p in parts if p.shape[-1]]

        try:
            pending = None
            nxt = first_path
            if nxt < paths:
                pending = (nxt, submit(nxt))
                chunks_run += 1
                nxt += plan.chunk
            while pending is not None:
                first, out = pending
                if nxt < paths:  # dispatch the next chunk before merging this one
                    pending = (nxt, submit(nxt))
                    chunks_run += 1
                    nxt += plan.chunk
                else:
                    pending = None
                cnt = min(plan.chunk, paths - first)
                if blocks:
                    # (C, K + 1, blocks); gathers across processes
                    b0 = first
                    bcols, tcols = split_columns(est)
                    got = jax.tree_util.tree_map(fetch, out)
                    bparts = own(got[0] if tcols else got, first, BLOCK)
                    tparts = own_tops(got[1], first) if tcols else [None] * len(bparts)
                    for part, tpart in zip(bparts, tparts, strict=True):  # device by device
                        nb = part.shape[-1]
                        valid = np.clip(paths - (b0 + np.arange(nb) * BLOCK), 0, BLOCK)
                        cols = {c.name: part[i] for i, c in enumerate(bcols)}
                        cols.update({c.name: tpart[i] for i, c in enumerate(tcols)})
                        acc.merge(cols, valid)
                        b0 += nb * BLOCK
                    if checkpoint is not None and main:
                        save_checkpoint(checkpoint, fingerprint, acc, extra_val)
                else:
                    outputs.append(
                        jax.tree_util.tree_map(
                            lambda v, f=first: np.concatenate(own(fetch(v), f, 1), axis=-1), out
                        )
                    )
                if bar is not None:
                    bar.update(cnt)
                if on_chunk is not None:
                    on_chunk(acc.paths_done if blocks else first + cnt, paths)
        finally:
            if bar is not None:
                bar.close()
    if blocks:
        return RunOutput(acc, extra_val, chunks_run)
    result = jax.tree_util.tree_map(lambda *v: np.concatenate(v, axis=-1), *outputs)
    return RunOutput(result, extra_val, chunks_run)


# -------------------------------------------------------------------------------------- trace
def trace(est: AbstractEstimator, key_words, rng: AbstractGenerator, paths: int, tile: int):
    """`est.trace(state)` for the states `0..K` of paths `0..tile-1` (one tile, one device):
    a pytree of NumPy arrays with leading axis `K + 1`. Paths at or beyond `paths` are padding."""
    est = est.program_view()
    dyn, static = eqx.partition(est, eqx.is_array)
    return _tracer(_StaticHalf(static), rng, tile, _options(est))(
        dyn, jnp.asarray(key_words, jnp.uint32), jnp.asarray(paths, jnp.uint32)
    )


@functools.lru_cache(maxsize=8)
def _tracer(half, rng, tile, options):
    def fn(dyn, key, n_paths):
        est = eqx.combine(dyn, half.static)
        idx = jnp.arange(tile, dtype=jnp.uint32)
        ctx = TileContext(key, idx, idx < n_paths, rng)

        def body(carry, inp):
            state, obs = carry
            k, x_k = inp
            rec = est.trace(state)
            return est.step(ctx, state, k, x_k), rec

        (state, _), recs = _scan_segments(est, ctx, est.init(ctx), body)
        last = est.trace(state)
        return jax.tree_util.tree_map(
            lambda *r: jnp.concatenate(list(r)),
            *recs,
            jax.tree_util.tree_map(lambda v: v[None], last),
        )

    return jax.jit(fn, compiler_options=dict(options))
