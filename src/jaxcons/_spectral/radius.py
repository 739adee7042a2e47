"""Spectral radius of the mean-square operators: dense, power iteration on the PSD cone, Arnoldi.

All operators here map PSD states to PSD states, so the spectral radius is itself an eigenvalue
with a PSD eigenvector (Krein–Rutman; see docs/theory/mean-square.md). Power iteration from a
PSD start converges to it where it is strictly dominant; Arnoldi (`scipy.sparse.linalg.eigs`,
warm-started) is the robust fallback; dense `eig` of the full matrix is the reference for small
problems.

`method="auto"`: dense when the state has at most `dense_max` numbers, otherwise a short power
iteration (`power_maxiter` steps) and, if that has not converged, Arnoldi from its last iterate.

Solver outcomes are explicit: an eigen-solve that does not reach its tolerance raises
`jaxcons.SolverError` (or, with `throw=False` in `spectral_radius`, returns a result with
`converged=False`); its number is never used silently.

Float policy: everything here runs in NumPy/SciPy float64 on the host, whatever
`jax_enable_x64` says. `spectral_radius_value` (the differentiable JAX entry point) requires
float64 to be enabled and raises `Float64RequiredError` otherwise.
"""

from __future__ import annotations

import contextlib
import functools

import jax
import numpy as np
import scipy.linalg as sla

from .._errors import InputError
from .._graph import require_spanning_tree
from .._validate import check_range, concrete
from .components import (
    downstream_components,
    grounded_block_rho_gradient,
    markov_node_block,
    markov_node_rho_gradient,
    markov_nodes_fit,
    node_block_values,
    node_rho_gradient,
    source_edges,
    split_blocks,
)
from .eigensolve import (  # noqa: F401  (re-exported)
    ARNOLDI_NCV,
    DENSE_ULPS,
    METHODS,
    SOLVER_COPIES,
    SpectralRadius,
    _arnoldi,
    _dense,
    _normalise,
    _perron_index,
    _power,
    _residual,
    eigenvalue_rounding,
    not_converged_error,
    solve_radius,
)
from .errors import require_x64
from .operators import IIDCore, MarkovCore, analysis_core, host_params, make_core
from .params import _analysis_model, params_from_arrays, weight_rescaled

#: `tau` times the largest edge weight up to which `rho(T_tau)` is computed: beyond it
#: `rho ~ c (tau a)^2`, and the eigen-solvers' norms square numbers of that size, which leave
#: float64's range far below `(tau a)^4 = 1e308` (a power iteration then returns 0).
TAU_WEIGHT_MAX = 1e50


def check_tau_scale(tau: float, weights, what: str) -> None:
    """Refuse (`InputError`) a `tau` whose product with the largest weight is beyond
    `TAU_WEIGHT_MAX`."""
    a = float(np.max(np.abs(np.asarray(weights, np.float64)))) if np.size(weights) else 1.0
    with np.errstate(over="ignore"):
        scale = float(tau) * a
    if not scale <= TAU_WEIGHT_MAX:
        raise InputError(
            f"tau: {float(tau):.6g} times the largest edge weight {a:.6g} is {scale:.3g}, above "
            f"{TAU_WEIGHT_MAX:g}: {what} grows as tau^2 there and its eigen-solve would square "
            "numbers beyond float64's range (compare tau with the threshold tau_dagger, whose "
            "solve never goes there)"
        )


DENSE_MAX = IIDCore.dense_max  # i.i.d. state size (numbers) up to which "auto" uses dense
DENSE_MAX_MARKOV = MarkovCore.dense_max  # the same for the Markov state


def _dense_fn(core, tau, adjoint=False):
    if adjoint:
        return lambda: core.dense(tau).T
    return lambda: core.dense(tau)


def _core_radius(core, tau, *, adjoint=False, throw=True, shown_tau=None, **kw) -> SpectralRadius:
    """`rho(T_tau)` of a host core; raises `SolverError` if not converged (unless `throw=False`).
    `shown_tau`: the step size the message names (the caller's, where the weights were
    rescaled for the solve)."""
    apply = (lambda x: core.adjoint(x, tau)) if adjoint else (lambda x: core.apply(x, tau))
    r = solve_radius(
        apply,
        core.state_shape,
        core.start(),
        dense_fn=_dense_fn(core, tau, adjoint),
        dense_max=core.dense_max,
        **kw,
    )
    if throw and not r.converged:
        shown = tau if shown_tau is None else shown_tau
        raise not_converged_error(r, f"rho(T_tau) at tau = {shown:.12g}", kw.get("tol", 1e-12))
    return r


def check_memory(core, max_bytes, what):
    """Refuse (`ProblemTooLargeError`, before any work) a solve whose state does not fit."""
    core.check_memory(SOLVER_COPIES, max_bytes, what)


def spectral_radius(
    model,
    tau: float,
    *,
    method: str = "auto",
    tol: float = 1e-12,
    maxiter: int | None = None,
    max_bytes: int | None = None,
    return_vector: bool = False,
    throw: bool = True,
) -> SpectralRadius:
    """`rho(T_tau)`: `rho(E[W⊗W](J⊗J))` (i.i.d.) or `rho(Gamma Theta)` (Markov).

    Mean-square consensus at step size `tau` iff `rho < 1` (Propositions 1 and 2).

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` with concrete parameters.
    - `tau`: the step size, `> 0`.
    - `method`: `"auto"` (default), `"dense"`, `"power"` or `"arnoldi"` (see the module doc).
      Under `"auto"` (without `return_vector`), on a network that is not strongly connected
      and whose components downstream of the source are single nodes, `rho` is the largest
      of the blocks' radii (`.method == "components"`: a node's block in closed form, or on
      the modes of its in-edges for a Markov model; the source component's on that component
      alone), as `tau_dagger` takes it; with components of several nodes downstream the same
      where `tau_dagger` takes them by blocks (each one's grounded block densely).
    - `tol`: relative residual `||T v - rho v|| / rho` to reach.
    - `maxiter`: iteration cap for power / Arnoldi.
    - `max_bytes`: memory cap (default 80% of available memory): a larger problem raises
      `ProblemTooLargeError` before any work.
    - `return_vector`: also return the Perron eigenvector (`.vector`).
    - `throw`: raise `SolverError` when the eigen-solve does not reach `tol` (default); with
      `throw=False` return the result with `converged=False` instead.

    **Returns:** a `SpectralRadius` (`.rho`, `.method`, `.iterations`, `.residual`,
    `.converged`, `.rounding`: an estimate of `rho`'s error from floating point, which is
    far above float64's epsilon where an edge's probability or weight is close to 0; the
    side of 1 that `rho` is on is certain only where `|rho - 1| > rounding`).

    **Raises:** `SpanningTreeError` if the graph has no directed spanning tree (then
    `rho(T_tau) = 1` for every `tau`: consensus is impossible); `SolverError` (see `throw`).

    >>> import jaxcons as jc
    >>> r = jc.spectral_radius(jc.IIDModel(jc.paper4(), 0.5), 1.0)
    >>> r.rho < 1, r.method
    (True, 'dense')
    """
    check_range("tau", tau, lo=0.0)
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if isinstance(tol, bool) or not (isinstance(tol, (int, float)) and 0.0 < tol < 0.1):
        raise InputError(f"tol must be a number in (0, 0.1), got {tol!r}")
    if maxiter is not None and (
        isinstance(maxiter, bool) or not isinstance(maxiter, (int, np.integer)) or maxiter < 1
    ):
        raise InputError(f"maxiter must be an integer >= 1 (or None), got {maxiter!r}")
    prm0 = host_params(model, "spectral_radius")
    check_tau_scale(float(tau), prm0.w, "rho(T_tau)")  # the user's tau and weights
    prm, e = weight_rescaled(prm0)
    require_spanning_tree(model.graph, "spectral_radius")
    # T_tau with weights a is T_{tau 2^e} with weights a / 2^e (exact): no overflow in a^2
    t = float(np.ldexp(float(tau), e))
    split = None
    if method == "auto" and not return_vector and prm.core in (IIDCore, MarkovCore):
        split = _radius_split(prm)
    if split is not None:
        return _blocks_radius(
            prm, split, t, tol=tol, maxiter=maxiter, max_bytes=max_bytes, throw=throw,
            shown_tau=float(tau),
        )  # fmt: skip
    prm.core.check_size(prm.n, prm.num_edges, SOLVER_COPIES, max_bytes, "spectral_radius")
    core = make_core(prm)
    return _core_radius(
        core,
        t,
        method=method,
        tol=tol,
        maxiter=maxiter,
        want_vector=return_vector,
        want_rounding=True,
        throw=throw,
        shown_tau=float(tau),
    )


def _radius_split(prm):
    """`(root, single nodes, GroundedBlocks)` where `rho(T_tau)` is taken block by block: the
    network (its edges, whatever their weights) is not strongly connected, a Markov node has
    at most `MARKOV_NODE_MAX_IN` in-edges and each component of several nodes a block within
    `BLOCK_STATE_MAX`; else `None`. A function of the structure."""
    split = downstream_components(prm.n, prm.edges, np.ones(len(prm.edges)))
    if split is None:
        return None
    root, comps = split
    parts = split_blocks(prm.n, prm.edges, prm.w, prm.q, prm.p, comps)
    if parts is None:
        return None
    singles, blocks = parts
    if prm.p is not None and singles.size and not markov_nodes_fit(prm.n, prm.edges, singles):
        return None
    return root, singles, blocks


def _block_parts(prm, split, tau, *, tol, maxiter, max_bytes, throw, shown_tau):
    """The diagonal blocks' radii at `tau` (`_radius_split`): a list of `(rho, rounding, kind,
    index)`, `kind` `"block"` (a component of several nodes: `index` into the split's
    `GroundedBlock`s), `"node"` (`index` into its single nodes) or `"source"`, and the source
    component's `SpectralRadius` (`None` for a source of one node)."""
    root, others, blocks = split
    markov = prm.p is not None
    parts = []
    eps = float(np.finfo(np.float64).eps)
    for i, b in enumerate(blocks):
        K = b.matrix(tau)
        ev, vl, vr = sla.eig(K, left=True, right=True)
        k = _perron_index(ev)
        rho = float(np.abs(ev).max())
        parts.append((rho, eigenvalue_rounding(K, vr[:, k], vl[:, k], rho), "block", i))
    if not others.size:
        pass
    elif markov:
        dst = np.array([b for _, b in prm.edges], np.int64)
        for i, v in enumerate(others):
            x = np.flatnonzero(dst == v)
            S, Pi = markov_node_block(prm.w[x], prm.p[x], prm.q[x])
            K = ((1.0 - tau * S) ** 2)[:, None] * Pi.T
            ev, vl, vr = sla.eig(K, left=True, right=True)
            k = _perron_index(ev)
            rho = float(np.abs(ev).max())
            parts.append((rho, eigenvalue_rounding(K, vr[:, k], vl[:, k], rho), "node", i))
    else:
        vals, size = node_block_values(prm.n, prm.edges, prm.w, prm.q, others, tau)
        scale = DENSE_ULPS * eps * np.maximum(1.0, size)
        rows = enumerate(zip(vals, scale, strict=True))
        parts += [(float(r), float(d), "node", i) for i, (r, d) in rows]
    src = None
    if root.size > 1:
        keep, sub_edges = source_edges(prm.edges, root)
        sub = params_from_arrays(
            prm.core, root.size, sub_edges, prm.w[keep], prm.q[keep],
            None if prm.p is None else prm.p[keep],
        )  # fmt: skip
        sub.core.check_size(sub.n, sub.num_edges, SOLVER_COPIES, max_bytes, "spectral_radius")
        src = _core_radius(
            make_core(sub), tau, method="auto", tol=tol, maxiter=maxiter, want_rounding=True,
            throw=throw, shown_tau=shown_tau,
        )  # fmt: skip
        parts.append((float(src.rho), float(src.rounding), "source", 0))
    return parts, src


def _top_part(parts):
    """`(rho, rounding, winner, tied)` of `_block_parts`: the largest radius, the rounding of
    the blocks whose radii are within their rounding of it, the first block with the largest
    radius, and whether another block's radius is within rounding of it (the eigenvalue is
    then, to float64's resolution, multiple: `rho` has no derivative there)."""
    rho = max(r for r, *_ in parts)
    i_top = next(i for i, (r, *_) in enumerate(parts) if r == rho)
    top = parts[i_top][1]
    near = [i for i, (r, d, *_) in enumerate(parts) if r + d >= rho - top]
    rounding = max(parts[i][1] for i in near)
    return rho, rounding, parts[i_top], len(near) > 1


def _blocks_radius(prm, split, tau, *, tol, maxiter, max_bytes, throw, shown_tau):
    """`rho(T_tau)` of a network that is not strongly connected (`_radius_split`): the largest
    of the diagonal blocks' radii (`components.py`), each single node's block in closed form
    (i.i.d.) or densely on the modes of its in-edges (Markov), each component of several
    nodes' grounded block densely (`GroundedBlock`), the source component's on that component
    alone. `.rounding` is that of the blocks whose radii are within their rounding of the
    largest."""
    parts, src = _block_parts(
        prm, split, tau, tol=tol, maxiter=maxiter, max_bytes=max_bytes, throw=throw,
        shown_tau=shown_tau,
    )  # fmt: skip
    rho, rounding, _, _ = _top_part(parts)
    if src is None:
        return SpectralRadius(rho, "components", 0, 0.0, True, None, rounding)
    return SpectralRadius(
        rho, "components", src.iterations, src.residual, src.converged, None, rounding
    )


def _blocks_rho_gradient(prm, split, tau: float, tol: float):
    """`(rho, g, source, tied)` of a network taken block by block (`_radius_split`): `g`
    shape `(3, E)` the derivative of `rho(T_tau)` in every edge's weight, `q` and `p` (zeros
    for i.i.d. links), followed by its derivative in `tau` (`g` flattened, length `3 E + 1`),
    that of the block with the largest radius (`components.py`); `source` 1 where that block
    is the source component's (whose derivative the caller takes on the component itself:
    `g` is then zero), `tied` 1 where another block's radius is within rounding of it."""
    parts, _ = _block_parts(
        prm, split, tau, tol=tol, maxiter=None, max_bytes=None, throw=True, shown_tau=tau
    )
    rho, _, (_, _, kind, i), tied = _top_part(parts)
    root, others, blocks = split
    g = np.zeros((3, len(prm.edges)))
    g_tau = 0.0
    if kind == "block":
        x, g[0, x], g[1, x], g[2, x], g_tau = grounded_block_rho_gradient(
            prm.n, prm.edges, prm.w, prm.q, prm.p, blocks[i].nodes, tau
        )
    elif kind == "node":
        dst = np.array([b for _, b in prm.edges], np.int64)
        x = np.flatnonzero(dst == others[i])
        if prm.p is not None:
            g[0, x], g[1, x], g[2, x], g_tau = markov_node_rho_gradient(
                prm.w[x], prm.p[x], prm.q[x], tau
            )
        else:
            g[0, x], g[1, x], g_tau = node_rho_gradient(prm.w[x], prm.q[x], tau)
    flat = np.concatenate([g.ravel(), [g_tau]])
    return rho, flat, float(kind == "source"), float(tied)


# ---------------------------------------------------------------- differentiable (JAX) side


def model_arrays(model):
    """`(core, n, edges, w, q, p)`: the model's core class and its parameters as float64 JAX
    arrays (traced or not); `p` is a zero placeholder for a model without `p`."""
    import jax.numpy as jnp

    model = _analysis_model(model)
    g = model.graph
    w, q, p = model.analysis_leaves()
    f64 = jnp.float64
    w = jnp.asarray(w, f64)
    q = jnp.asarray(q, f64)
    p = jnp.zeros_like(q) if p is None else jnp.asarray(p, f64)
    return analysis_core(model), g.n, tuple(g.edges), w, q, p


def jax_operator(core, n, edges):
    """`(w, q, p, tau, X) -> T_tau(X)` in JAX, for the derivative rules."""
    src = np.array([e[0] for e in edges])
    dst = np.array([e[1] for e in edges])
    return lambda w, q, p, tau, X: core.jax_apply(w, q, p, tau, X, n=n, src=src, dst=dst)


def state_shape(core, n, edges):
    return core.state_shape_of(n, edges)


def host_core(core, n, edges, w, q, p):
    return core.from_arrays(n, edges, w, q, p)


#: The first exception raised inside a host callback (`host_call`) run in a `host_errors`
#: block, and how many such blocks are open: XLA may run the callback on a worker thread, so
#: these are module-level slots, not thread-locals.
_HOST_ERROR: list = [None]
_HOST_BLOCKS: list = [0]


@contextlib.contextmanager
def host_errors():
    """Raise a host callback's own exception (a `SolverError`, say) as itself, where JAX would
    log it with the callback machinery's traceback and raise a `JaxRuntimeError`. Inside the
    block a failing callback returns NaN and records its exception, which is raised when the
    block ends (a computation run in it is waited for: `block`). Under the caller's own
    `jax.jit`, where the callback runs after the block, it raises JAX's error."""
    _HOST_ERROR[0] = None
    _HOST_BLOCKS[0] += 1
    try:
        yield
    except jax.errors.JaxRuntimeError:
        if _HOST_ERROR[0] is None:
            raise
    finally:
        _HOST_BLOCKS[0] -= 1
    err, _HOST_ERROR[0] = _HOST_ERROR[0], None
    if err is not None:
        raise err from None


def block(x):
    """Wait for `x` (arrays; tracers pass through), so that its host callbacks have run."""
    try:
        return jax.block_until_ready(x)
    except (TypeError, AttributeError, jax.errors.TracerArrayConversionError):
        return x


def host_call(fn, shapes, *args):
    """`jax.pure_callback` of a host function returning a tuple of float64 arrays of `shapes`.

    The values travel as raw bits (`uint32` pairs, converted back with `bitcast_convert_type`):
    XLA may run the callback on a worker thread where a scoped `jax.enable_x64(True)` of the
    caller is not in force, and JAX would then canonicalise float64 outputs to float32.
    """
    import jax.numpy as jnp

    out_types = tuple(jax.ShapeDtypeStruct(tuple(sh) + (2,), jnp.uint32) for sh in shapes)

    def cb(*a):
        try:
            outs = fn(*a)
        except Exception as exc:  # kept for `host_errors`, which raises it as itself
            if not _HOST_BLOCKS[0]:
                raise
            if _HOST_ERROR[0] is None:
                _HOST_ERROR[0] = exc
            outs = tuple(np.full(sh, np.nan) for sh in shapes)
        return tuple(
            np.ascontiguousarray(np.asarray(o, np.float64))
            .view(np.uint32)
            .reshape(tuple(sh) + (2,))
            for o, sh in zip(outs, shapes, strict=True)
        )

    res = jax.pure_callback(cb, out_types, *args, vmap_method="sequential")
    return tuple(jax.lax.bitcast_convert_type(r, jnp.float64) for r in res)


def perron_pair(core, tau, *, method="auto", tol=1e-12, v0=None):
    """Right and left Perron eigenvectors `(rho, U, V)` of `T_tau` (left: of the adjoint)."""
    r = _core_radius(core, tau, method=method, tol=tol, want_vector=True, v0=v0)
    l = _core_radius(core, tau, method=method, tol=tol, want_vector=True, adjoint=True)
    return r.rho, l.vector, r.vector


def spectral_radius_value(model, tau, *, method: str = "auto", tol: float = 1e-12):
    """`rho(T_tau)` as a differentiable JAX scalar (w.r.t. `tau`, `q`, `p` and weights).

    The value comes from the host solver (`jax.pure_callback`); the derivative is
    `d rho = <U, (dT) V> / <U, V>` with the right/left Perron eigenvectors `V`, `U`
    (a `jax.custom_jvp`), so `jax.grad`, `jax.jacfwd`, `jit` and `vmap` work. Needs float64
    (`Float64RequiredError` otherwise).

    Under `method="auto"`, a network that `spectral_radius` takes block by block (not strongly
    connected: `.method == "components"`) is taken so here too, with the same value; the
    derivative is then that of the block with the largest radius (a node's closed form, a small
    block's Perron pair, or the source component's own operator), and NaN where another
    block's radius equals it to rounding (a multiple eigenvalue: `rho` has no derivative
    there).

    >>> import jax, jaxcons as jc
    >>> with jax.enable_x64(True):
    ...     g = jax.grad(lambda q: jc.spectral_radius_value(jc.IIDModel(jc.paper4(), q), 1.0))(0.5)
    ...     positive = bool(g > 0)  # at tau = 1, more reliable links raise rho here
    >>> positive
    True
    """

    require_x64("spectral_radius_value")
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    check_range("tau", tau, lo=0.0)  # as spectral_radius (a traced tau is not checked)
    core, n, edges, w, q, p = model_arrays(model)
    require_spanning_tree(model.graph, "spectral_radius_value")
    by_blocks = method == "auto" and _structure_split(core, n, edges) is not None
    if not by_blocks:
        core.check_size(n, len(edges), SOLVER_COPIES, None, "spectral_radius_value")
    t_c, w_c = concrete(tau), concrete(w)
    if t_c is not None and w_c is not None:  # as spectral_radius (traced values: not checked)
        check_tau_scale(float(t_c), w_c, "rho(T_tau)")
    import jax.numpy as jnp

    tau = jnp.asarray(tau, jnp.float64)
    with host_errors():
        if by_blocks:
            return block(_rho_blocks_jit(w, q, p, tau, core=core, n=n, edges=edges, tol=float(tol)))
        return block(
            _rho_jit(w, q, p, tau, core=core, n=n, edges=edges, method=method, tol=float(tol))
        )


def _structure_params(core_cls, n, edges, w, q, p):
    return params_from_arrays(
        core_cls, n, edges, np.asarray(w, np.float64), np.asarray(q, np.float64),
        np.asarray(p, np.float64) if core_cls.uses_p else None,
    )  # fmt: skip


@functools.lru_cache(maxsize=64)
def _structure_split(core_cls, n, edges):
    """`_radius_split` of a structure (it depends on the structure alone: placeholder
    parameters), `None` where `rho` is not taken block by block."""
    if core_cls not in (IIDCore, MarkovCore):
        return None
    e = len(edges)
    half = np.full(e, 0.5)
    return _radius_split(_structure_params(core_cls, n, edges, np.ones(e), half, half))


@functools.partial(jax.jit, static_argnames=("core", "n", "edges", "tol"))
def _rho_blocks_jit(w, q, p, tau, *, core, n, edges, tol):
    return _rho_blocks_fn(core, n, edges, tol)(w, q, p, tau)


@functools.lru_cache(maxsize=64)
def _rho_blocks_fn(core_cls, n, edges, tol):
    """The `custom_jvp` `rho(T_tau)` of a structure taken block by block (`_radius_split`): the
    value as `spectral_radius` takes it; the derivative that of the block with the largest
    radius (`_blocks_rho_gradient`; the source component's on that component alone, through
    its own `_rho_fn`), NaN where another block's radius is within rounding of it."""
    import jax.numpy as jnp

    E = len(edges)
    root = _structure_split(core_cls, n, edges)[0]
    keep, sub_edges = source_edges(edges, root)
    sub_f = _rho_fn(core_cls, int(root.size), sub_edges, "auto", tol) if root.size > 1 else None

    def _split(w, q, p):
        prm = _structure_params(core_cls, n, edges, w, q, p)
        return prm, _radius_split(prm)

    def _rho(w, q, p, tau):
        prm, split = _split(w, q, p)
        t = float(tau)
        return (
            _blocks_radius(
                prm, split, t, tol=tol, maxiter=None, max_bytes=None, throw=True, shown_tau=t
            ).rho,
        )

    def _grad(w, q, p, tau):
        prm, split = _split(w, q, p)
        return _blocks_rho_gradient(prm, split, float(tau), tol)

    @jax.custom_jvp
    def f(w, q, p, tau):
        return host_call(_rho, ((),), w, q, p, tau)[0]

    @f.defjvp
    def f_jvp(primals, tangents):
        rho, g, source, tied = jax.lax.stop_gradient(
            host_call(_grad, ((), (3 * E + 1,), (), ()), *primals)
        )
        flat = jnp.concatenate([jnp.ravel(t) for t in tangents])
        d = jnp.dot(g, flat)
        if sub_f is not None:

            def on_source(_):
                w, q, p, tau = primals
                dw, dq, dp, dtau = tangents
                sub = (w[keep], q[keep], p[keep], tau)
                return jax.jvp(sub_f, sub, (dw[keep], dq[keep], dp[keep], dtau))[1]

            d = d + jax.lax.cond(source > 0, on_source, lambda _: jnp.zeros_like(d), None)
        return rho, d * jnp.where(tied > 0, jnp.nan, 1.0)

    return f


@functools.partial(jax.jit, static_argnames=("core", "n", "edges", "method", "tol"))
def _rho_jit(w, q, p, tau, *, core, n, edges, method, tol):
    return _rho_fn(core, n, edges, method, tol)(w, q, p, tau)


@functools.lru_cache(maxsize=64)
def _rho_fn(core_cls, n, edges, method, tol):
    import jax.numpy as jnp

    shape = state_shape(core_cls, n, edges)
    T = jax_operator(core_cls, n, edges)

    def _rho(w, q, p, tau):
        core = host_core(core_cls, n, edges, w, q, p)
        return (_core_radius(core, float(tau), method=method, tol=tol).rho,)

    def _pair(w, q, p, tau):
        core = host_core(core_cls, n, edges, w, q, p)
        return perron_pair(core, float(tau), method=method, tol=tol)

    @jax.custom_jvp
    def f(w, q, p, tau):
        return host_call(_rho, ((),), w, q, p, tau)[0]

    @f.defjvp
    def f_jvp(primals, tangents):
        rho, U, V = host_call(_pair, ((), shape, shape), *primals)
        U, V = jax.lax.stop_gradient(U), jax.lax.stop_gradient(V)
        _, dg = jax.jvp(lambda *a: jnp.vdot(U, T(*a, V)), primals, tangents)
        return rho, dg / jnp.vdot(U, V)

    return f
