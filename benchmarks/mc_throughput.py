"""Monte Carlo throughput of `jaxcons.simulate` against NumPy and Numba, in one run.

Cases (issue 2): (a) paper4, i.i.d. q=0.5, tau=1, x0=[5,2,1,1], 1e6 paths, 50 steps; (b) cycle:32,
q=0.6, tau=1, 1e5 paths, 200 steps; (c) the Markov variant of (a), p=0.6, q=0.9. Path-steps/s
(paths x steps / wall time of a warm run; the first call's extra time is reported as compile),
peak RSS, a vectorised NumPy baseline and a Numba kernel (same threefry counters, so the same
numbers as jaxcons) of the same estimate, ratios; a breakdown (RNG / update / statistics) and a
PRNG comparison. Writes benchmarks/results/mc_throughput.json.

Run: `.venv/bin/python benchmarks/mc_throughput.py [--devices 2] [--quick]`.
The script sets the number of host CPU devices itself (explicitly, before JAX starts).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time

ap = argparse.ArgumentParser()
ap.add_argument("--devices", type=int, default=os.cpu_count() or 1)
ap.add_argument("--quick", action="store_true", help="10x fewer paths (smoke test)")
ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "mc_throughput.json"))
ARGS = ap.parse_args()

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", ARGS.devices)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcons as jc  # noqa: E402
from jaxcons import _kernels as K  # noqa: E402

SCALE = 10 if ARGS.quick else 1


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def best_of(fn, reps=3):
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


# ----------------------------------------------------------------------------- baselines
def numpy_estimate(graph, kind, q, p, tau, x0, paths, steps, seed=0, chunk=100_000):
    """Vectorised NumPy: (N, chunk) states, Bernoulli draws from numpy's Generator."""
    rng = np.random.default_rng(seed)
    src, dst = graph.src, graph.dst
    e = graph.num_edges
    s_x2 = np.zeros(steps + 1)
    s_d2 = np.zeros(steps + 1)
    done = 0
    while done < paths:
        c = min(chunk, paths - done)
        x = np.repeat(np.asarray(x0, np.float32)[:, None], c, axis=1)
        b = None
        for k in range(steps + 1):
            xx = x.max(0) - x.min(0)
            s_x2[k] += np.sum(xx.astype(np.float64) ** 2)
            s_d2[k] += np.sum(((x - x.mean(0)) ** 2).astype(np.float64))
            if k == steps:
                break
            u = rng.random((e, c), dtype=np.float32)
            if kind == "iid" or b is None:
                prob = q if kind == "iid" else q / (p + q)
                b = u < prob
            else:
                b = np.where(b, u < 1 - p, u < q)
            w = b.astype(np.float32)
            deg = np.zeros_like(x)
            acc = np.zeros_like(x)
            np.add.at(deg, dst, w) if e > 64 else [deg.__setitem__(dst[i], deg[dst[i]] + w[i]) for i in range(e)]
            for i in range(e):
                acc[dst[i]] += w[i] * x[src[i]]
            x = (1 - tau * deg) * x + tau * acc
        done += c
    return s_x2 / paths, s_d2 / paths


def make_numba_kernel():
    import numba as nb

    M32 = np.uint64(0xFFFFFFFF)

    @nb.njit(inline="always")
    def rotl(x, r):
        return ((x << np.uint64(r)) | (x >> np.uint64(32 - r))) & M32

    @nb.njit(inline="always")
    def tf20(k0, k1, x0, x1):
        k2 = (k0 ^ k1 ^ np.uint64(0x1BD11BDA)) & M32
        ks = (k0, k1, k2)
        rot = (13, 15, 26, 6, 17, 29, 16, 24)
        x0 = (x0 + k0) & M32
        x1 = (x1 + k1) & M32
        for r in range(20):
            x0 = (x0 + x1) & M32
            x1 = rotl(x1, rot[r % 8])
            x1 = x1 ^ x0
            if r % 4 == 3:
                s = (r + 1) // 4
                x0 = (x0 + ks[s % 3]) & M32
                x1 = (x1 + ks[(s + 1) % 3] + np.uint64(s)) & M32
        return x0, x1

    @nb.njit(parallel=True, fastmath=False)
    def kernel(n, src, dst, thr_init, thr_on, thr_off, markov, tau, x0, paths, steps, skeys):
        e = src.shape[0]
        m = (e + 1) // 2
        nth = nb.get_num_threads()
        acc = np.zeros((nth, steps + 1, 2))
        per = (paths + nth - 1) // nth
        for t in nb.prange(nth):
            x = np.empty(n, np.float32)
            b = np.zeros(e, np.bool_)
            degs = np.zeros(n, np.float32)
            accs = np.zeros(n, np.float32)
            words = np.empty(2 * m, np.uint64)
            for p in range(t * per, min(paths, (t + 1) * per)):
                for i in range(n):
                    x[i] = x0[i]
                for k in range(steps + 1):
                    hi = x[0]
                    lo = x[0]
                    mu = 0.0
                    for i in range(n):
                        hi = max(hi, x[i])
                        lo = min(lo, x[i])
                        mu += np.float64(x[i])
                    mu /= n
                    d2 = 0.0
                    for i in range(n):
                        d2 += (np.float64(x[i]) - mu) ** 2
                    xx = np.float64(hi - lo)
                    acc[t, k, 0] += xx * xx
                    acc[t, k, 1] += d2
                    if k == steps:
                        break
                    for j in range(m):
                        y0, y1 = tf20(skeys[k, 0], skeys[k, 1], np.uint64(p), np.uint64(j))
                        words[2 * j] = y0
                        words[2 * j + 1] = y1
                    for j in range(e):
                        if markov and k > 0:
                            thr = thr_on[j] if b[j] else thr_off[j]
                        else:
                            thr = thr_init[j]
                        b[j] = words[j] < thr
                    for i in range(n):
                        degs[i] = 0.0
                        accs[i] = 0.0
                    for j in range(e):
                        if b[j]:
                            degs[dst[j]] += np.float32(1.0)
                            accs[dst[j]] += x[src[j]]
                    for i in range(n):
                        x[i] = (np.float32(1.0) - tau * degs[i]) * x[i] + tau * accs[i]
        tot = np.zeros((steps + 1, 2))
        for t in range(nth):
            tot += acc[t]
        return tot / paths

    return kernel


def numba_estimate(kernel, model, tau, x0, paths, steps, seed=0):
    g = model.graph
    kw = K.seed_key_words(seed)
    skeys = np.array([[int(v) for v in K.step_key(kw, k)] for k in range(steps)] or [[0, 0]],
                     dtype=np.uint64)

    def thr(prob):
        t, a = K.on_thresholds(jnp.asarray(prob, jnp.float32))
        return np.where(np.asarray(a), 2**32, np.asarray(t)).astype(np.uint64)

    markov = model.kind == "markov"
    thr_init = thr(model.initial_on_prob())
    thr_on = thr(1 - model.p) if markov else thr_init
    thr_off = thr(model.q) if markov else thr_init
    out = kernel(g.n, g.src.astype(np.int64), g.dst.astype(np.int64), thr_init, thr_on, thr_off,
                 markov, np.float32(tau), np.asarray(x0, np.float32), paths, steps, skeys)
    return out[:, 0], out[:, 1]


# ---------------------------------------------------------------------------------- cases
CASES = {
    "a": dict(graph="paper4", kind="iid", q=0.5, p=None, tau=1.0, x0=[5, 2, 1, 1], paths=10**6, steps=50),
    "b": dict(graph="cycle:32", kind="iid", q=0.6, p=None, tau=1.0, x0=None, paths=10**5, steps=200),
    "c": dict(graph="paper4", kind="markov", q=0.9, p=0.6, tau=1.0, x0=[5, 2, 1, 1], paths=10**6, steps=50),
}


def run_case(name, c, kernel):
    g = jc.from_spec(c["graph"])
    x0 = c["x0"] if c["x0"] is not None else list(np.arange(g.n, dtype=float))
    model = jc.IIDModel(g, c["q"]) if c["kind"] == "iid" else jc.MarkovModel(g, p=c["p"], q=c["q"])
    paths, steps = c["paths"] // SCALE, c["steps"]
    work = paths * steps

    def go():
        return jc.simulate(model, c["tau"], x0, paths=paths, steps=steps, seed=0, progress=False)

    t = time.perf_counter()
    first = go()
    t_first = time.perf_counter() - t
    t_run, res = best_of(go, 3)
    # answer check: jaxcons and the Numba kernel use the same counters -> same draws
    nb_paths = min(paths, 20_000)
    r_small = jc.simulate(model, c["tau"], x0, paths=nb_paths, steps=steps, seed=0, progress=False)
    nbx2, nbd2 = numba_estimate(kernel, model, c["tau"], x0, nb_paths, steps)
    check = float(np.max(np.abs(nbd2 - r_small.mean_d2) / np.maximum(r_small.mean_d2, 1e-300)))
    assert check < 1e-4, f"case {name}: Numba and jaxcons disagree (rel {check:g})"
    assert np.array_equal(first.mean_d2, res.mean_d2)
    t_nb, _ = best_of(lambda: numba_estimate(kernel, model, c["tau"], x0, paths, steps), 2)
    np_paths = min(paths, 100_000)
    t_np, (npx2, npd2) = best_of(lambda: numpy_estimate(g, c["kind"], c["q"], c["p"], c["tau"], x0,
                                                        np_paths, steps), 1)
    # the NumPy estimate is independent (other generator): agree within 5 combined s.e. at k=5
    k = 5
    z = (npd2[k] - res.mean_d2[k]) / np.hypot(res.se_d2[k], res.se_d2[k] * np.sqrt(paths / np_paths))
    out = {
        "graph": c["graph"], "model": c["kind"], "paths": paths, "steps": steps,
        "jaxcons_path_steps_per_s": work / t_run, "jaxcons_wall_s": t_run,
        "jaxcons_compile_s": max(t_first - t_run, 0.0),
        "numba_path_steps_per_s": work / t_nb, "numpy_path_steps_per_s": np_paths * steps / t_np,
        "numpy_paths_timed": np_paths, "numpy_z_at_k5": float(z),
        "ratio_vs_numpy": (work / t_run) / (np_paths * steps / t_np),
        "ratio_vs_numba": (work / t_run) / (work / t_nb),
        "numba_vs_jaxcons_max_rel_diff_mean_d2": check, "peak_rss_mb_so_far": rss_mb(),
        "devices": res.metadata["devices"], "chunk_size": res.metadata["chunk_size"],
        "tile": res.metadata["tile"],
    }
    print(f"({name}) {c['graph']:>8s} {c['kind']:>6s}: jaxcons {out['jaxcons_path_steps_per_s']:.3g}"
          f" path-steps/s (compile {out['jaxcons_compile_s']:.1f}s), NumPy "
          f"{out['numpy_path_steps_per_s']:.3g} (x{out['ratio_vs_numpy']:.2f}), Numba "
          f"{out['numba_path_steps_per_s']:.3g} (jaxcons/Numba {out['ratio_vs_numba']:.2f}), "
          f"peak RSS {out['peak_rss_mb_so_far']:.0f} MB", flush=True)
    return out


# ----------------------------------------------------------------------- breakdown, PRNGs
def breakdown(T=2048, steps=50, reps=20):
    """One device, one tile: RNG alone, RNG + update, everything (the driver's tile program)."""
    from jaxcons._simulate import _tile_run

    m = jc.IIDModel(jc.paper4(), 0.5)
    kw = jnp.asarray(K.seed_key_words(0))
    idx = jnp.arange(T, dtype=jnp.uint32)
    x0 = jnp.asarray([5.0, 2, 1, 1], jnp.float32)

    def rng_only(kw, idx):
        def body(c, k):
            w = K.edge_bits(kw, idx, k, 4)
            return c ^ w[0] ^ w[1] ^ w[2] ^ w[3], None
        return jax.lax.scan(body, idx, jnp.arange(steps, dtype=jnp.uint32))[0]

    def rng_update(kw, idx):
        x = jnp.broadcast_to(x0[:, None], (4, T))

        def body(x, k):
            return K.consensus_step(m.graph, x, K.draw_edges(m, K.edge_bits(kw, idx, k, 4), None), 1.0), None
        return jax.lax.scan(body, x, jnp.arange(steps, dtype=jnp.uint32))[0]

    def full(kw, idx):
        return _tile_run(m, kw, idx, idx < 10**7, jnp.ones(steps, jnp.float32), x0, steps=steps,
                         init="fixed", dtype=jnp.float32, eps=1e-6, rounds=20, block=512, keep=0)

    out = {}
    with jax.enable_x64(True):
        for name, f in (("rng_only", rng_only), ("rng_update", rng_update), ("full", full)):
            fj = jax.jit(f)
            jax.block_until_ready(fj(kw, idx))
            t, _ = best_of(lambda: [jax.block_until_ready(fj(kw, idx)) for _ in range(reps)], 3)
            out[name] = T * steps * reps / t
    print("breakdown (1 device, tile 2048, paper4): " + ", ".join(f"{k} {v:.3g}" for k, v in out.items()))
    return out


def prngs(n=1 << 22):
    """uint32 words/s of JAX's PRNG implementations and ours, one device, 4 x n/4 words."""
    out = {}
    shape = (4, n // 4)
    for impl in ("threefry2x32", "rbg", "unsafe_rbg"):
        key = jax.random.key(0, impl=impl)
        f = jax.jit(lambda k: jax.random.bits(k, shape, jnp.uint32))
        jax.block_until_ready(f(key))
        t, _ = best_of(lambda: jax.block_until_ready(f(key)), 5)
        out[impl] = n / t
    with jax.threefry_partitionable(True) if hasattr(jax, "threefry_partitionable") else _null():
        key = jax.random.key(0, impl="threefry2x32")
        f = jax.jit(lambda k: jax.random.bits(k, shape, jnp.uint32))
        jax.block_until_ready(f(key))
        t, _ = best_of(lambda: jax.block_until_ready(f(key)), 5)
        out["threefry2x32_partitionable"] = n / t
    kw = jnp.asarray(K.seed_key_words(0))
    idx = jnp.arange(n // 4, dtype=jnp.uint32)
    for r in (20, 13):
        f = jax.jit(lambda kw, idx: K.edge_bits(kw, idx, 3, 4, rounds=r))
        jax.block_until_ready(f(kw, idx))
        t, _ = best_of(lambda: jax.block_until_ready(f(kw, idx)), 5)
        out[f"jaxcons_edge_bits_threefry2x32-{r}"] = n / t
    print("PRNG words/s: " + ", ".join(f"{k} {v:.3g}" for k, v in out.items()))
    return out


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def main():
    kernel = make_numba_kernel()
    print(f"jax {jax.__version__}, {len(jax.devices())} host devices, {os.cpu_count()} cores", flush=True)
    results = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                           "python": sys.version.split()[0], "jax": jax.__version__,
                           "jaxcons": jc.__version__, "devices": len(jax.devices())},
               "quick": ARGS.quick, "cases": {}}
    for name, c in CASES.items():
        results["cases"][name] = run_case(name, c, kernel)
    results["breakdown_path_steps_per_s"] = breakdown()
    results["prng_words_per_s"] = prngs()
    a = results["cases"]["a"]
    results["targets_case_a"] = {"path_steps_per_s_2e8": a["jaxcons_path_steps_per_s"] >= 2e8,
                                 "vs_numpy_4x": a["ratio_vs_numpy"] >= 4}
    os.makedirs(os.path.dirname(ARGS.out), exist_ok=True)
    jc._io.atomic_write_text(ARGS.out, json.dumps(results, indent=2) + "\n")
    print(f"wrote {ARGS.out}")


if __name__ == "__main__":
    main()
