"""Design with optax: allocate per-edge reliabilities (or edge weights) to maximise `tau_dagger`.

The gradient of the threshold comes from `tau_dagger_value` (implicit differentiation with the
Perron eigenvectors); the constraints are built into smooth parametrisations, so any optax
optimizer applies unchanged:

- reliabilities: `q_e = sigmoid(z_e + c(z))` with the shift `c(z)` solving `sum_e q_e = B`
  (a monotone 1-D equation; its derivative by the implicit function theorem), which maps `R^E`
  onto `{0 < q_e < 1, sum_e q_e = B}` for `0 < B < E`;
- weights: `a = A softmax(z)` (`a_e > 0`, `sum_e a_e = A`; the threshold scales as `1/a`, so
  the total must be fixed).

The threshold is not a concave function of the allocation: gradient ascent finds a stationary
point (the first-order optimality conditions hold there, see the tests), not necessarily the best
allocation. In particular the uniform start can be a saddle point: on a graph where two edges play
symmetric roles at `q_e = B / E` their gradients stay equal and the ascent never separates them,
while the best allocation turns one of them off. `starts > 1` adds random starts (seeded) and
keeps the best run.

Float policy: these functions run their JAX part inside `with jax.enable_x64(True):` (a scoped
setting, not a global one) and return NumPy float64 results.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from ._errors import InputError
from ._results import AbstractResult
from ._spectral.threshold import tau_dagger_value
from ._validate import check_range, concrete


class DesignResult(AbstractResult):
    """Outcome of a design run.

    **Attributes:**

    - `what`: `"q"` (reliabilities) or `"weights"`.
    - `values`: shape `(E,)`, the best allocation found.
    - `uniform`: shape `(E,)`, the uniform allocation with the same budget.
    - `tau_dagger`, `tau_dagger_uniform`: the thresholds of both.
    - `gain`: `tau_dagger - tau_dagger_uniform` (>= 0: the run starts at the uniform allocation
      and keeps the best iterate); `relative_gain`: `gain / tau_dagger_uniform`.
    - `history`: shape `(steps + 1,)`, the threshold at each iterate of the best run.
    - `starts`: the number of runs (the uniform start, then random starts).
    """

    what: str = eqx.field(static=True)
    values: np.ndarray
    uniform: np.ndarray
    tau_dagger: float
    tau_dagger_uniform: float
    gain: float
    relative_gain: float
    history: np.ndarray
    starts: int = 1

    def columns(self) -> dict[str, np.ndarray]:
        """One row per edge: `edge` (its index), `value` (the allocation found), `uniform`.
        `history` is in `to_dict()`."""
        return {
            "edge": np.arange(len(self.values)),
            "value": np.asarray(self.values, np.float64),
            "uniform": np.asarray(self.uniform, np.float64),
        }


def capped_simplex(z, budget: float):
    """`q = sigmoid(z + c)` with `sum(q) = budget`, differentiable in `z` (shape `(E,)`)."""
    import jax
    import jax.numpy as jnp

    @jax.custom_jvp
    def shift(z):
        lo = -jnp.max(z) - 60.0
        hi = -jnp.min(z) + 60.0

        def body(_, b):
            lo, hi = b
            mid = 0.5 * (lo + hi)
            big = jnp.sum(jax.nn.sigmoid(z + mid)) > budget
            return jnp.where(big, lo, mid), jnp.where(big, mid, hi)

        lo, hi = jax.lax.fori_loop(0, 200, body, (lo, hi))
        return 0.5 * (lo + hi)

    @shift.defjvp
    def shift_jvp(primals, tangents):
        (z,), (dz,) = primals, tangents
        c = shift(z)
        s = jax.nn.sigmoid(z + c)
        ds = s * (1 - s)
        return c, -jnp.sum(ds * dz) / jnp.sum(ds)

    return jax.nn.sigmoid(z + shift(z))


def _optimizer(optimizer, learning_rate):
    """`optimizer` (an `optax.GradientTransformation`), or Adam at `learning_rate`."""
    import optax

    if optimizer is None:
        return optax.adam(learning_rate)
    if not (
        callable(getattr(optimizer, "init", None)) and callable(getattr(optimizer, "update", None))
    ):
        raise InputError(
            f"optimizer must be an optax.GradientTransformation (e.g. optax.adam(0.05)) or None, "
            f"got {optimizer!r}"
        )
    return optimizer


def _run(objective, z0, steps, optimizer, to_values):
    import jax
    import optax

    opt_state = optimizer.init(z0)

    @jax.jit
    def step(z, opt_state):
        val, g = jax.value_and_grad(lambda z: -objective(z))(z)
        updates, opt_state = optimizer.update(g, opt_state, z)
        return optax.apply_updates(z, updates), opt_state, -val

    z = z0
    hist, best_val, best_z = [], -np.inf, z0
    for _ in range(steps):
        z_new, opt_state, val = step(z, opt_state)
        val = float(val)  # threshold at z (before the update)
        hist.append(val)
        if val > best_val:
            best_val, best_z = val, z
        z = z_new
    final = float(objective(z))
    hist.append(final)
    if final > best_val:
        best_val, best_z = final, z
    return best_val, np.asarray(to_values(best_z), np.float64), np.asarray(hist)


def _check_steps(steps, learning_rate, starts=1):
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise InputError(f"steps must be an integer >= 0, got {steps!r}")
    check_range("learning_rate", learning_rate, lo=0.0)
    if isinstance(starts, bool) or not isinstance(starts, (int, np.integer)) or starts < 1:
        raise InputError(f"starts must be an integer >= 1, got {starts!r}")


def _multi_start(objective, E, steps, opt, to_values, starts, seed):
    """The uniform start `z = 0`, then `starts - 1` random starts `z ~ N(0, 0.5^2)`; the best run.

    Returns `(best, values, history, uniform_value)` (`uniform_value`: the threshold at `z = 0`).
    """
    import jax
    import jax.numpy as jnp

    best, values, hist = _run(objective, jnp.zeros(E), steps, opt, to_values)
    t_u = float(hist[0]) if steps else best
    for k in range(1, starts):
        z0 = 0.5 * jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(seed), k), (E,))
        b, v, h = _run(objective, z0, steps, opt, to_values)
        if b > best:
            best, values, hist = b, v, h
    return best, values, hist, t_u


def design_reliabilities(
    model,
    budget: float,
    *,
    steps: int = 100,
    learning_rate: float = 0.05,
    optimizer=None,
    starts: int = 1,
    seed: int = 0,
) -> DesignResult:
    """Allocate per-edge `q_e` (sum `budget`, each in `(0, 1)`) to maximise the threshold.

    **Arguments:**

    - `model`: an `IIDModel` (or `MarkovModel`: its recovery probabilities `q` are designed,
      `p` kept); its own `q` is ignored.
    - `budget`: `B` with `0 < B < E`.
    - `steps`, `learning_rate`: the optax run (default `optax.adam(learning_rate)`);
      `optimizer`: any `optax.GradientTransformation` instead.
    - `starts`: runs from the uniform allocation (1, the default) and `starts - 1` random
      starts (`seed`); the best is kept. The uniform start alone can stop at a saddle point
      (see the module docstring).

    **Returns:** a `DesignResult`; `gain` is the improvement over `q_e = B / E`.

    >>> import jaxcons as jc
    >>> r = jc.design_reliabilities(jc.IIDModel(jc.paper4(), 0.5), 2.0, steps=5)
    >>> r.gain >= 0, round(float(r.values.sum()), 6)
    (True, 2.0)
    """
    import jax
    import jax.numpy as jnp

    _check_steps(steps, learning_rate, starts)
    E = model.graph.num_edges
    check_range("budget", budget, lo=0.0, hi=float(E), hi_open=True)
    model.graph.require_spanning_tree("design_reliabilities")
    budget = float(budget)
    with jax.enable_x64(True):
        base = jax.tree_util.tree_map(
            lambda x: jnp.asarray(np.asarray(x, np.float64)) if eqx.is_array(x) else x, model
        )

        def objective(z):
            q = capped_simplex(z, budget)
            return tau_dagger_value(eqx.tree_at(lambda m: m.q, base, q))

        opt = _optimizer(optimizer, learning_rate)
        best, values, hist, t_u = _multi_start(
            objective, E, steps, opt, lambda z: capped_simplex(z, budget), starts, seed
        )
    uniform = np.full(E, budget / E)
    return DesignResult(
        "q", values, uniform, best, t_u, best - t_u, (best - t_u) / t_u, hist, starts
    )


def design_weights(
    model,
    total: float | None = None,
    *,
    steps: int = 100,
    learning_rate: float = 0.05,
    optimizer=None,
    starts: int = 1,
    seed: int = 0,
) -> DesignResult:
    """Allocate edge weights `a_e > 0` with `sum_e a_e = total` to maximise the threshold.

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` (its own weights are ignored).
    - `total`: the weight budget `A > 0` (default: the sum of the model's current weights).
    - `steps`, `learning_rate`, `optimizer`, `starts`, `seed`: as in `design_reliabilities`.

    **Returns:** a `DesignResult`; `gain` is the improvement over `a_e = A / E`.
    """
    import jax
    import jax.numpy as jnp

    _check_steps(steps, learning_rate, starts)
    E = model.graph.num_edges
    if total is None:
        w = concrete(model.graph.weights)
        total = float(np.sum(w))
    check_range("total (weight budget)", total, lo=0.0)
    model.graph.require_spanning_tree("design_weights")
    total = float(total)
    with jax.enable_x64(True):
        base = jax.tree_util.tree_map(
            lambda x: jnp.asarray(np.asarray(x, np.float64)) if eqx.is_array(x) else x, model
        )

        def to_w(z):
            return total * jax.nn.softmax(z)

        def objective(z):
            return tau_dagger_value(eqx.tree_at(lambda m: m.graph.weights, base, to_w(z)))

        opt = _optimizer(optimizer, learning_rate)
        best, values, hist, t_u = _multi_start(objective, E, steps, opt, to_w, starts, seed)
    uniform = np.full(E, total / E)
    return DesignResult(
        "weights", values, uniform, best, t_u, best - t_u, (best - t_u) / t_u, hist, starts
    )
