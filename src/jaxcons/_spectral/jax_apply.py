"""The second-moment operators in JAX, for the derivative rules only: applied once to a fixed
eigenvector with the parameters traced (the heavy linear algebra is host side, `operators.py`)."""

from __future__ import annotations


def iid_apply_jax(w, q, tau, S, *, n: int, src, dst):
    """JAX version of `IIDCore.apply` (dense `Lq`), differentiable in `w`, `q`, `tau`, `S`."""
    import jax
    import jax.numpy as jnp

    qa = q * w
    Lq = jnp.zeros((n, n), S.dtype).at[dst, dst].add(qa).at[dst, src].add(-qa)
    ca2 = (q - q * q) * w * w
    i, j = dst, src
    d = jax.ops.segment_sum(ca2 * (S[i, i] - S[i, j] - S[j, i] + S[j, j]), i, num_segments=n)
    LS = Lq @ S
    SL = S @ Lq.T
    X = S - tau * (LS + SL) + tau * tau * (Lq @ SL + jnp.diag(d))
    X = X - X.mean(axis=-1, keepdims=True)
    return X - X.mean(axis=-2, keepdims=True)


def markov_apply_jax(w, p, q, tau, X, *, n: int, src, dst):
    """JAX version of `MarkovCore.apply` on shape `(2,)*E + (n, n)`."""
    import jax.numpy as jnp

    E = len(src)
    Y = X
    for e in range(E):
        i, j = int(dst[e]), int(src[e])
        on = jnp.arange(2, dtype=X.dtype).reshape((1,) * e + (2,) + (1,) * (E - e - 1) + (1,))
        Y = Y.at[..., i, :].add(-tau * w[e] * on * (X[..., i, :] - X[..., j, :]))
    Z = Y
    for e in range(E):
        i, j = int(dst[e]), int(src[e])
        on = jnp.arange(2, dtype=X.dtype).reshape((1,) * e + (2,) + (1,) * (E - e - 1) + (1,))
        Z = Z.at[..., :, i].add(-tau * w[e] * on * (Y[..., :, i] - Y[..., :, j]))
    Z = Z - Z.mean(axis=-1, keepdims=True)
    Z = Z - Z.mean(axis=-2, keepdims=True)
    for e in range(E):
        P = jnp.stack([jnp.stack([1 - q[e], q[e]]), jnp.stack([p[e], 1 - p[e]])])
        Z = jnp.moveaxis(jnp.tensordot(P, Z, axes=([0], [e])), 0, e)
    return Z
