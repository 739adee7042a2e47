"""The Perron eigenpair of a compiled operator by Krylov-Schur, with the basis in JAX.

The operators here preserve the PSD cone, so their spectral radius is the eigenvalue of
largest real part (Krein-Rutman). Each cycle extends an `m`-step Arnoldi basis (classical
Gram-Schmidt with a second pass where the first cancelled; one compiled program per step, the
basis updated in place), takes the Ritz value of largest real part and stops when its Ritz
residual `|h_{m+1,m} y_m| / |theta|` is below `tol`; otherwise it restarts from the Schur
vectors of the `m / 2` Ritz values of largest real part (Krylov-Schur: a restart keeps what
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
def _arnoldi_step(fn, m: int, shape: tuple):
    """One Arnoldi step as one compiled program: `w = fn(V[j], *args)`, orthogonalised against
    `V[:j+1]` (classical Gram-Schmidt, a second pass where the first cancelled) and stored,
    normalised, in `V[j+1]` (in place: the store is a second program, `_store`, so that the
    step only reads the basis and XLA need not copy it to update it). The new vector is
    written into a donated buffer of the caller (`scratch`, the previous step's vector, already
    stored): no fresh allocation of a state per step."""
    import jax.numpy as jnp

    def step(V, j, args, scratch):
        del scratch  # its buffer holds the result
        w = fn(V[j].reshape(shape), *args).reshape(-1)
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
        return w / safe, h, beta

    run = jax.jit(step, donate_argnums=(3,))
    store = _store()

    def f(V, j, args, scratch):
        """`(V, h, beta, q)`; `scratch` (a flat state, donated) is not valid afterwards, `q`
        (the new vector, also in `V[j+1]`) is the next step's `scratch`."""
        q, h, beta = run(V, j, args, scratch)
        return store(V, q, j + 1), h, beta, q

    return f


@functools.lru_cache(maxsize=1)
def _store():
    return jax.jit(lambda V, q, i: V.at[i].set(q), donate_argnums=(0,))


@functools.lru_cache(maxsize=32)
def _restart(m: int):
    """The kept Schur vectors, then the last basis vector: one program for every `keep` (the
    rows of `Q` from `keep` on are zero, `keep` is traced)."""
    import jax.numpy as jnp

    def f(V, Q, keep):
        return jnp.zeros_like(V).at[:m].set(Q @ V[:m]).at[keep].set(V[m])

    return jax.jit(f, donate_argnums=(0,))


@functools.lru_cache(maxsize=32)
def _combine():
    return jax.jit(lambda y, V: y @ V[: y.shape[0]])


@functools.lru_cache(maxsize=32)
def _first(m: int, size: int):
    import jax.numpy as jnp

    def f(x):
        x = x.reshape(-1)
        return jnp.zeros((m + 1, size), x.dtype).at[0].set(x / jnp.linalg.norm(x))

    return jax.jit(f)


def _rightmost(Hm):
    vals, vecs = np.linalg.eig(Hm)
    i = int(np.argmax(vals.real))
    y = np.real(vecs[:, i])
    return float(vals[i].real), y / np.linalg.norm(y)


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
    `counter(k)` is called after each application (progress). Raises `SolverError` when
    `max_restarts` cycles do not reach `tol`. With `true_residual`, the residual returned is
    `|fn(x) - rho x| / |rho|` from one more application (counted), by the same compiled step
    (no other program to compile), instead of the Ritz estimate.
    """
    import jax.numpy as jnp
    import scipy.linalg as sla

    shape = tuple(shape)
    size = int(np.prod(shape))
    m = int(max(3, min(m, size - 1)))
    step = _arnoldi_step(fn, m, shape)
    comb = _combine()
    V = _first(m, size)(jnp.asarray(v0, jnp.float64).reshape(shape))
    scratch = jnp.zeros(size, jnp.float64)
    H = np.zeros((m + 1, m))
    k, apps, est, theta = 0, 0, np.inf, np.nan
    for _ in range(max_restarts):
        end = m
        invariant = False
        for j in range(k, m):
            V, h, beta, scratch = step(V, j, args, scratch)
            apps += 1
            if counter is not None:
                counter(1)
            H[: j + 1, j] = np.asarray(h)[: j + 1]
            b = float(beta)
            H[j + 1, j] = b
            if b <= 1e-14 * max(1.0, float(np.abs(H[: j + 1, j]).max())):
                end, invariant = j + 1, True  # an invariant subspace: exact Ritz values
                break
            if j + 1 < m and j + 1 >= min_basis:
                # the Ritz residual after every step, not only at the end of a cycle: a warm
                # start close to the eigenvector stops after a few applications
                th, yy = _rightmost(H[: j + 1, : j + 1])
                if abs(float(H[j + 1, : j + 1] @ yy)) / max(abs(th), 1e-300) <= tol:
                    end = j + 1
                    break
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
                del V
                V1, h, beta, scratch = step(_first(m, size)(xj.reshape(shape)), 0, args, scratch)
                del V1, scratch
                apps += 1
                if counter is not None:
                    counter(1)
                rq = float(np.asarray(h)[0])
                est = float(np.hypot(float(beta), rq - theta)) / max(abs(theta), 1e-300)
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
        V = _restart(m)(V, jnp.asarray(Q), keep)
        Hn = np.zeros((m + 1, m))
        Hn[:keep, :keep] = T[:keep, :keep]
        Hn[keep, :keep] = H[m, m - 1] * Z[m - 1, :keep]
        H, k = Hn, keep
    raise SolverError(
        f"the Arnoldi eigen-solve did not converge in {max_restarts} restarts of {m} steps "
        f"({apps} operator applications; Ritz residual {est:.3g}, tolerance {tol:.3g}): "
        "loosen radius_tol or use method='brent'"
    )
