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
ap.add_argument(
    "--out", default=os.path.join(os.path.dirname(__file__), "results", "mc_throughput.json")
)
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
            np.add.at(deg, dst, w) if e > 64 else [
                deg.__setitem__(dst[i], deg[dst[i]] + w[i]) for i in range(e)
            ]
            for i in range(e):
                acc[dst[i]] += w[i] * x[src[i]]
            x = (1 - tau * deg) * x + tau * acc
        done += c
    return s_x2 / paths, s_d2 / paths


#: Paths per lane batch of the Numba kernel (the SIMD width of its inner loops; 64 measured best
#: of 16/64/256 on the 2-core AVX-512 machine).
NUMBA_LANES = 64


def _numba_threefry_source() -> str:
    """Threefry-2x32-20 as straight-line code (uint64 lanes masked to 32 bits: Numba promotes
    uint32 arithmetic), so LLVM unrolls nothing and vectorises the lane loop around it."""
    rot = (13, 15, 26, 6, 17, 29, 16, 24)
    out = [
        "def tf20(k0, k1, x0, x1):",
        "    k2 = (k0 ^ k1 ^ np.uint64(0x1BD11BDA)) & M32",
        "    x0 = (x0 + k0) & M32",
        "    x1 = (x1 + k1) & M32",
    ]
    for r in range(20):
        rr = rot[r % 8]
        out += [
            "    x0 = (x0 + x1) & M32",
            f"    x1 = (((x1 << np.uint64({rr})) | (x1 >> np.uint64({32 - rr}))) & M32) ^ x0",
        ]
        if r % 4 == 3:
            s = (r + 1) // 4
            ka, kb = ("k0", "k1", "k2")[s % 3], ("k0", "k1", "k2")[(s + 1) % 3]
            out += [f"    x0 = (x0 + {ka}) & M32", f"    x1 = (x1 + {kb} + np.uint64({s})) & M32"]
    return "\n".join(out + ["    return x0, x1", ""])


def make_numba_kernel():
    """The strongest plain Numba kernel we could write for the estimate: `parallel=True`,
    `fastmath=True`, `prange` over batches of `NUMBA_LANES` paths, every inner loop over the
    lanes (SIMD), the same Threefry-2x32-20 counters as jaxcons (so the same numbers, checked),
    float64 accumulation of sum X^2 and sum ||d||^2 per step into per-thread rows."""
    import numba as nb

    ns = {"np": np, "M32": np.uint64(0xFFFFFFFF)}
    exec(_numba_threefry_source(), ns)  # noqa: S102 - generated straight-line code
    tf20 = nb.njit(inline="always", fastmath=True)(ns["tf20"])
    W = NUMBA_LANES

    @nb.njit(parallel=True, fastmath=True)
    def kernel(n, src, dst, thr_init, thr_on, thr_off, markov, tau, x0, paths, steps, skeys):
        e = src.shape[0]
        m = (e + 1) // 2
        nbat = (paths + W - 1) // W
        nth = nb.get_num_threads()
        acc = np.zeros((nth, steps + 1, 2))
        for bi in nb.prange(nbat):
            tid = nb.get_thread_id()
            x = np.empty((n, W), np.float32)
            xn = np.empty((n, W), np.float32)
            deg = np.empty((n, W), np.float32)
            ac = np.empty((n, W), np.float32)
            bb = np.zeros((e, W), np.uint8)
            wd = np.empty((2 * m, W), np.uint64)
            p0 = bi * W
            for i in range(n):
                for lane in range(W):
                    x[i, lane] = x0[i]
            for k in range(steps + 1):
                s2x = 0.0
                s2d = 0.0
                for lane in range(W):
                    if p0 + lane < paths:
                        hi = x[0, lane]
                        lo = x[0, lane]
                        mu = 0.0
                        for i in range(n):
                            v = x[i, lane]
                            hi = max(hi, v)
                            lo = min(lo, v)
                            mu += np.float64(v)
                        mu /= n
                        d2 = 0.0
                        for i in range(n):
                            dv = np.float64(x[i, lane]) - mu
                            d2 += dv * dv
                        xx = np.float64(hi - lo)
                        s2x += xx * xx
                        s2d += d2
                acc[tid, k, 0] += s2x
                acc[tid, k, 1] += s2d
                if k == steps:
                    break
                k0 = skeys[k, 0]
                k1 = skeys[k, 1]
                for j in range(m):
                    for lane in range(W):
                        y0, y1 = tf20(k0, k1, np.uint64(p0 + lane), np.uint64(j))
                        wd[2 * j, lane] = y0
                        wd[2 * j + 1, lane] = y1
                for j in range(e):
                    for lane in range(W):
                        if markov and k > 0:
                            t = thr_on[j] if bb[j, lane] else thr_off[j]
                        else:
                            t = thr_init[j]
                        bb[j, lane] = wd[j, lane] < t
                deg[:] = 0.0
                ac[:] = 0.0
                for j in range(e):
                    dj = dst[j]
                    sj = src[j]
                    for lane in range(W):
                        bj = np.float32(bb[j, lane])
                        deg[dj, lane] += bj
                        ac[dj, lane] += bj * x[sj, lane]
                for i in range(n):
                    for lane in range(W):
                        xn[i, lane] = (np.float32(1.0) - tau * deg[i, lane]) * x[
                            i, lane
                        ] + tau * ac[i, lane]
                x, xn = xn, x
        tot = np.zeros((steps + 1, 2))
        for t in range(nth):
            tot += acc[t]
        return tot / paths

    return kernel


def numba_inputs(model, tau, x0, steps, seed=0):
    """The Numba kernel's inputs (step keys, uint32 thresholds as jaxcons computes them),
    prepared once, outside the timed region."""
    g = model.graph
    kw = K.seed_key_words(seed)
    skeys = np.array(
        [[int(v) for v in K.step_key(kw, k)] for k in range(steps)] or [[0, 0]], dtype=np.uint64
    )

    def thr(prob):
        t, a = K.on_thresholds(jnp.asarray(prob, jnp.float32))
        return np.where(np.asarray(a), 2**32, np.asarray(t)).astype(np.uint64)

    markov = model.kind == "markov"
    thr_init = thr(model.initial_on_prob())
    thr_on = thr(1 - model.p) if markov else thr_init
    thr_off = thr(model.q) if markov else thr_init
    return (
        g.n,
        g.src.astype(np.int64),
        g.dst.astype(np.int64),
        thr_init,
        thr_on,
        thr_off,
        markov,
        np.float32(tau),
        np.asarray(x0, np.float32),
        skeys,
    )


def numba_estimate(kernel, inputs, paths, steps):
    *head, skeys = inputs
    out = kernel(*head, paths, steps, skeys)
    return out[:, 0], out[:, 1]


# ---------------------------------------------------------------------------------- cases
CASES = {
    "a": dict(
        graph="paper4", kind="iid", q=0.5, p=None, tau=1.0, x0=[5, 2, 1, 1], paths=10**6, steps=50
    ),
    "b": dict(
        graph="cycle:32", kind="iid", q=0.6, p=None, tau=1.0, x0=None, paths=10**5, steps=200
    ),
    "c": dict(
        graph="paper4", kind="markov", q=0.9, p=0.6, tau=1.0, x0=[5, 2, 1, 1], paths=10**6, steps=50
    ),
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
    t_run, res = best_of(go, 5)
    # answer check: jaxcons and the Numba kernel use the same counters -> same draws
    nb_paths = min(paths, 20_000)
    r_small = jc.simulate(model, c["tau"], x0, paths=nb_paths, steps=steps, seed=0, progress=False)
    nb_in = numba_inputs(model, c["tau"], x0, steps)
    t = time.perf_counter()
    nbx2, nbd2 = numba_estimate(kernel, nb_in, nb_paths, steps)
    t_nb_first = time.perf_counter() - t  # includes Numba's compilation on the first case
    check = float(np.max(np.abs(nbd2 - r_small.mean_d2) / np.maximum(r_small.mean_d2, 1e-300)))
    assert check < 1e-4, f"case {name}: Numba and jaxcons disagree (rel {check:g})"
    assert np.array_equal(first.mean_d2, res.mean_d2)
    t_nb, _ = best_of(lambda: numba_estimate(kernel, nb_in, paths, steps), 3)
    np_paths = min(paths, 100_000)
    t_np, (npx2, npd2) = best_of(
        lambda: numpy_estimate(g, c["kind"], c["q"], c["p"], c["tau"], x0, np_paths, steps), 1
    )
    # the NumPy estimate is independent (other generator): agree within 5 combined s.e. at k=5
    k = 5
    z = (npd2[k] - res.mean_d2[k]) / np.hypot(
        res.se_d2[k], res.se_d2[k] * np.sqrt(paths / np_paths)
    )
    out = {
        "graph": c["graph"],
        "model": c["kind"],
        "paths": paths,
        "steps": steps,
        "jaxcons_path_steps_per_s": work / t_run,
        "jaxcons_wall_s": t_run,
        "jaxcons_compile_s": max(t_first - t_run, 0.0),
        "numba_path_steps_per_s": work / t_nb,
        "numba_first_call_s": t_nb_first,
        "numba_lanes": NUMBA_LANES,
        "numpy_path_steps_per_s": np_paths * steps / t_np,
        "numpy_paths_timed": np_paths,
        "numpy_z_at_k5": float(z),
        "ratio_vs_numpy": (work / t_run) / (np_paths * steps / t_np),
        "ratio_vs_numba": (work / t_run) / (work / t_nb),
        "numba_vs_jaxcons_max_rel_diff_mean_d2": check,
        "peak_rss_mb_so_far": rss_mb(),
        "devices": res.metadata["devices"],
        "chunk_size": res.metadata["chunk_size"],
        "tile": res.metadata["tile"],
    }
    print(
        f"({name}) {c['graph']:>8s} {c['kind']:>6s}: jaxcons {out['jaxcons_path_steps_per_s']:.3g}"
        f" path-steps/s (compile {out['jaxcons_compile_s']:.1f}s), NumPy "
        f"{out['numpy_path_steps_per_s']:.3g} (x{out['ratio_vs_numpy']:.2f}), Numba "
        f"{out['numba_path_steps_per_s']:.3g} (jaxcons/Numba {out['ratio_vs_numba']:.2f}), "
        f"peak RSS {out['peak_rss_mb_so_far']:.0f} MB",
        flush=True,
    )
    return out


# ----------------------------------------------------------------------- breakdown, PRNGs
def breakdown(T=16384, steps=50, reps=10):
    """One device, one tile, paper4, the simulator's pieces as it runs them (packed edge masks,
    per-node rows, same compiler options): the RNG alone (edge masks), RNG + update, and the
    full tile program (RNG + update + float64 block statistics)."""
    from jaxcons._simulate import _compiler_options, _tile_run

    m = jc.IIDModel(jc.paper4(), 0.5)
    kw = jnp.asarray(K.seed_key_words(0))
    idx = jnp.arange(T, dtype=jnp.uint32)
    x0 = jnp.asarray([5.0, 2, 1, 1], jnp.float32)

    def rng_only(kw, idx):
        def body(c, k):
            return c ^ K.edge_masks(m, kw, idx, k, None)[0], None

        return jax.lax.scan(body, idx, jnp.arange(steps, dtype=jnp.uint32))[0]

    def rng_update(kw, idx):
        x = tuple(jnp.full((T,), v, jnp.float32) for v in (5.0, 2, 1, 1))
        masks = K.edge_masks(m, kw, idx, 0, None)

        def body(c, k):
            x, masks = c
            xn = K.consensus_rows(m.graph, x, K.mask_rows(masks, 4), 1.0)
            return (xn, K.edge_masks(m, kw, idx, k + 1, masks)), None

        return jax.lax.scan(body, (x, masks), jnp.arange(steps, dtype=jnp.uint32))[0][0]

    def full(kw, idx):
        return _tile_run(
            m,
            kw,
            idx,
            idx < 10**7,
            jnp.ones(steps, jnp.float32),
            x0,
            steps=steps,
            init="fixed",
            dtype=jnp.float32,
            eps=1e-6,
            rounds=20,
            block=512,
            keep=0,
        )

    out = {}
    with jax.enable_x64(True):
        for name, f in (("rng_only", rng_only), ("rng_update", rng_update), ("full", full)):
            fj = jax.jit(f, compiler_options=_compiler_options())
            jax.block_until_ready(fj(kw, idx))
            t, _ = best_of(lambda: [jax.block_until_ready(fj(kw, idx)) for _ in range(reps)], 3)
            out[name] = T * steps * reps / t
    print(
        f"breakdown (1 device, tile {T}, paper4, path-steps/s): "
        + ", ".join(f"{k} {v:.3g}" for k, v in out.items())
    )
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
    print(
        f"jax {jax.__version__}, {len(jax.devices())} host devices, {os.cpu_count()} cores, "
        f"load average {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    results = {
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "python": sys.version.split()[0],
            "jax": jax.__version__,
            "jaxcons": jc.__version__,
            "devices": len(jax.devices()),
        },
        "quick": ARGS.quick,
        "cases": {},
    }
    for name, c in CASES.items():
        results["cases"][name] = run_case(name, c, kernel)
    results["breakdown_path_steps_per_s"] = breakdown()
    results["prng_words_per_s"] = prngs()
    a = results["cases"]["a"]
    results["targets_case_a"] = {
        "path_steps_per_s_2e8": a["jaxcons_path_steps_per_s"] >= 2e8,
        "vs_numpy_4x": a["ratio_vs_numpy"] >= 4,
        "jaxcons_over_numba": a["ratio_vs_numba"],
    }
    results["load_average_after"] = os.getloadavg()
    print(
        "\ncase  jaxcons      NumPy        Numba        x NumPy  jaxcons/Numba  compile(s)  RSS(MB)"
    )
    for name, r in results["cases"].items():
        print(
            f" ({name})  {r['jaxcons_path_steps_per_s']:.3g}  {r['numpy_path_steps_per_s']:.3g}  "
            f"{r['numba_path_steps_per_s']:.3g}  {r['ratio_vs_numpy']:7.2f}  "
            f"{r['ratio_vs_numba']:13.2f}  {r['jaxcons_compile_s']:10.1f}  "
            f"{r['peak_rss_mb_so_far']:7.0f}"
        )
    os.makedirs(os.path.dirname(ARGS.out), exist_ok=True)
    jc._io.atomic_write_text(ARGS.out, json.dumps(results, indent=2) + "\n")
    print(f"wrote {ARGS.out}")


if __name__ == "__main__":
    main()
