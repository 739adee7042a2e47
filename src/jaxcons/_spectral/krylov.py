"""The Perron eigenpair of a compiled operator by Krylov-Schur, with the basis in JAX.

The operators here preserve the PSD cone, so their spectral radius is the eigenvalue of
largest real part (Krein-Rutman). Each cycle extends an `m`-step Arnoldi basis (classical
Gram-Schmidt with a second pass where the first cancelled; the steps of a cycle are one
compiled program, a loop whose carry is the basis, updated in place), takes the Ritz value of
largest real part and stops when its Ritz residual `|h_{m+1,m} y_m| / |theta|` is below
`tol`; otherwise it restarts from the Schur vectors of the `m / 2` Ritz values of largest real
part (Krylov-Schur: a restart keeps what
the basis learnt). A warm start (the previous root-find step's vector) needs a small basis, a
cold one a larger. The state never leaves the JAX side between applications (no host copies).

Must run under `jax.enable_x64(True)`.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from .._errors import SolverError


@functools.lru_cache(maxsize=32)
def _arnoldi_cycle(fn, m: int, shape: tuple):
    """Arnoldi steps `k, k+1, ...` up to `jmax - 1` as one compiled program (a while loop),
    stopping after the first step whose Ritz residual (from `min_basis` vectors on) is below
    `tol` or that finds an invariant subspace.

    Step `j`: `w = fn(V[j], *args)`, orthogonalised against `V[:j+1]` (classical Gram-Schmidt,
    a second pass where the first cancelled), stored normalised in `V[j+1]`, its coefficients
    in column `j` of `H`. The basis `V` is the loop's carry and is donated, so it is updated in
    place; the loop's intermediates (the operator's, a state each) are allocated once per
    program rather than once per application. Returns `(V, H, end, invariant)`: `end` columns
    of `H` filled."""
    import jax.numpy as jnp

    idx = jnp.arange(m)

    def ritz_residual(H, j):
        # the Ritz value of largest real part of H[:j+1, :j+1], padded to m x m with a
        # diagonal below every eigenvalue of the block (|lambda| <= its Frobenius norm), and
        # |h_{j+1,j} y_j| / |theta| for its unit vector y
        inside = idx <= j
        blk = jnp.where(inside[:, None] & inside[None, :], H[:m, :m], 0.0)
        pad = -(1.0 + 2.0 * jnp.linalg.norm(blk))
        vals, vecs = jnp.linalg.eig(blk + jnp.diag(jnp.where(inside, 0.0, pad)))
        i = jnp.argmax(vals.real)
        y = jnp.real(vecs[:, i])
        y = y / jnp.linalg.norm(y)
        theta = vals.real[i]
        return jnp.abs(H[j + 1, j] * y[j]) / jnp.maximum(jnp.abs(theta), 1e-300)

    def cycle(V, H, k, jmax, tol, min_basis, args):
        def body(c):
            V, H, j, _, _ = c
            w = fn(jax.lax.dynamic_index_in_dim(V, j, keepdims=False).reshape(shape), *args)
            w = w.reshape(-1)
            mask = (jnp.arange(m + 1) <= j).astype(w.dtype)
            n0 = jnp.linalg.norm(w)
            h = (V @ w) * mask
            w = w - h @ V
            beta = jnp.linalg.norm(w)

            def again(a):  # DGKS: a second pass only where the first cancelled much of w
                w, h, _ = a
                h2 = (V @ w) * mask
                w = w - h2 @ V
                return w, h + h2, jnp.linalg.norm(w)

            w, h, beta = jax.lax.cond(beta < 0.7071 * n0, again, lambda a: a, (w, h, beta))
            safe = jnp.where(beta > 0, beta, 1.0)
            V = jax.lax.dynamic_update_index_in_dim(V, w / safe, j + 1, 0)
            H = H.at[:, j].set(h.at[j + 1].set(beta))
            invariant = beta <= 1e-14 * jnp.maximum(1.0, jnp.max(jnp.abs(h)))
            check = (j + 1 >= min_basis) & (j + 1 < m)
            est = jax.lax.cond(check, ritz_residual, lambda H, j: jnp.inf, H, j)
            return V, H, j + 1, invariant, est <= tol

        def cond(c):
            _, _, j, invariant, done = c
            return (j < jmax) & ~invariant & ~done

        V, H, j, invariant, _ = jax.lax.while_loop(
            cond, body, (V, H, k, jnp.asarray(False), jnp.asarray(False))
        )
        return V, H, j, invariant

    return jax.jit(cycle, donate_argnums=(0,))


#: columns of the basis per block of the in-place restart (its intermediates stay small)
RESTART_BLOCK = 1 << 15


def _block_of(size: int) -> int | None:
    """The largest divisor of `size` up to `RESTART_BLOCK`, or `None` when it is small (a
    loop over tiny blocks would cost more than the copy it saves)."""
    for d in range(min(size, RESTART_BLOCK), 0, -1):
        if size % d == 0:
            return d if d >= min(size, RESTART_BLOCK >> 6) else None
    return None


@functools.lru_cache(maxsize=32)
def _restart(m: int, size: int):
    """The kept Schur vectors, then the last basis vector: one program for every `keep` (the
    rows of `Q` from `keep` on are zero, `keep` is traced). The basis is donated and
    rewritten in place, a block of columns at a time (each block's new rows depend on its old
    rows only), so no second basis is allocated."""
    import jax.numpy as jnp

    blk = _block_of(size)
    if blk is None:

        def f(V, Q, keep):
            return jnp.zeros_like(V).at[:m].set(Q @ V[:m]).at[keep].set(V[m])

        return jax.jit(f, donate_argnums=(0,))

    def g(V, Q, keep):
        def body(c, V):
            old = jax.lax.dynamic_slice_in_dim(V, c * blk, blk, axis=1)
            new = jnp.concatenate([Q @ old[:m], jnp.zeros_like(old[m:])], 0)
            new = jax.lax.dynamic_update_index_in_dim(new, old[m], keep, 0)
            return jax.lax.dynamic_update_slice_in_dim(V, new, c * blk, axis=1)

        return jax.lax.fori_loop(0, size // blk, body, V)

    return jax.jit(g, donate_argnums=(0,))


@functools.lru_cache(maxsize=32)
def _combine():
    return jax.jit(lambda y, V: y @ V[: y.shape[0]])


@functools.lru_cache(maxsize=1)
def _set_first():
    """`x / |x|` into row 0 of a donated basis (the other rows are left as they are)."""
    import jax.numpy as jnp

    return jax.jit(lambda V, x: V.at[0].set(x / jnp.linalg.norm(x)), donate_argnums=(0,))


@functools.lru_cache(maxsize=32)
def _first(m: int, size: int):
    import jax.numpy as jnp

    def f(x):
        x = x.reshape(-1)
        return jnp.zeros((m + 1, size), x.dtype).at[0].set(x / jnp.linalg.norm(x))

    return jax.jit(f)


def perron_arnoldi(
    fn,
    args,
    shape,
    v0,
    *,
    tol: float,
    m: int,
    max_restarts: int = 500,
    counter=None,
    min_basis: int = 2,
    true_residual: bool = False,
):
    """`(rho, x, applications, residual)`: the eigenvalue of largest real part of
    `x -> fn(x, *args)` (a pure JAX function on float64 arrays of `shape`, hashable: it keys
    the compiled step) and its unit eigenvector (flat), by Krylov-Schur (an `m`-step Arnoldi
    basis, restarted from the Schur vectors of its `m / 2` Ritz values of largest real part, so
    a restart keeps what the basis learnt).

    The Ritz residual is checked after every step from a basis of `min_basis` vectors on
    (a warm start close to the eigenvector stops early), and at the end of each cycle.
    `counter(k)` is called after each cycle with its `k` applications (progress). Raises
    `SolverError` when `max_restarts` cycles do not reach `tol`. With `true_residual`, the
    residual returned is `|fn(x) - rho x| / |rho|` from one more application (counted), by
    the same compiled program (one step; no other program to compile), instead of the Ritz
    estimate.
    """
    import jax.numpy as jnp
    import scipy.linalg as sla

    shape = tuple(shape)
    size = int(np.prod(shape))
    m = int(max(3, min(m, size - 1)))
    run = _arnoldi_cycle(fn, m, shape)
    comb = _combine()
    V = _first(m, size)(jnp.asarray(v0, jnp.float64).reshape(shape))
    H = np.zeros((m + 1, m))
    k, apps, est, theta = 0, 0, np.inf, np.nan
    # the Ritz residual is checked after every step, not only at the end of a cycle: a warm
    # start close to the eigenvector stops after a few applications
    check = (jnp.float64(tol), jnp.int32(min_basis))
    for _ in range(max_restarts):
        V, Hj, end, inv = run(V, jnp.asarray(H), jnp.int32(k), jnp.int32(m), *check, args)
        H = np.array(Hj)
        end, invariant = int(end), bool(inv)  # invariant: exact Ritz values
        apps += end - k
        if counter is not None:
            counter(end - k)
        Hm = H[:end, :end]
        vals, vecs = np.linalg.eig(Hm)
        i = int(np.argmax(vals.real))
        theta = float(vals[i].real)
        y = np.real(vecs[:, i])
        y = y / np.linalg.norm(y)
        est = 0.0 if invariant else abs(float(H[end, :end] @ y)) / max(abs(theta), 1e-300)
        if est <= tol:
            yp = np.zeros(m + 1)
            yp[:end] = y
            xj = comb(jnp.asarray(yp), V)
            if true_residual:
                # one step from x alone: h[0] = <x, fn(x)>, beta = |fn(x) - h[0] x|, so
                # |fn(x) - theta x|^2 = beta^2 + (h[0] - theta)^2 (x is a unit vector)
                V = _set_first()(V, xj)  # the basis buffer again, in place
                one = (jnp.int32(0), jnp.int32(1), jnp.float64(0.0), jnp.int32(m))
                V, h, _, _ = run(V, jnp.zeros((m + 1, m)), *one, args)
                del V
                apps += 1
                if counter is not None:
                    counter(1)
                rq, beta = float(h[0, 0]), float(h[1, 0])
                est = float(np.hypot(beta, rq - theta)) / max(abs(theta), 1e-300)
            x = np.asarray(xj)
            return theta, x / np.linalg.norm(x), apps, est
        # restart: keep the Schur vectors of the m/2 Ritz values of largest real part
        order = np.sort(vals.real)[::-1]
        cut = order[max(1, m // 2) - 1] - 1e-9 * max(1.0, float(np.abs(vals).max()))
        try:
            T, Z, keep = sla.schur(Hm, output="real", sort=lambda re, im, c=cut: re >= c)
        except np.linalg.LinAlgError:  # a reordering that rounding upset: plain restart
            keep = 0
        if not 1 <= keep <= m - 2:
            T, Z, keep = np.array([[theta]]), y[:, None], 1
        Q = np.zeros((m, m))
        Q[:keep] = Z[:, :keep].T
        V = _restart(m, size)(V, jnp.asarray(Q), keep)
        Hn = np.zeros((m + 1, m))
        Hn[:keep, :keep] = T[:keep, :keep]
        Hn[keep, :keep] = H[m, m - 1] * Z[m - 1, :keep]
        H, k = Hn, keep
    raise SolverError(
        f"the Arnoldi eigen-solve did not converge in {max_restarts} restarts of {m} steps "
        f"({apps} operator applications; Ritz residual {est:.3g}, tolerance {tol:.3g}): "
        "loosen radius_tol or use method='brent'"
    )
