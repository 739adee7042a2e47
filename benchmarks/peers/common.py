"""The benchmark cases, as plain arrays every peer can use."""

from __future__ import annotations

import dataclasses
import platform

import numpy as np


def processor() -> str:
    """The processor's model name and its widest vector extension (Linux), else the platform's
    word for it."""
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
    except OSError:
        return platform.processor() or platform.machine()
    name = next(
        (ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), ""
    )
    flags = next(
        (ln.split(":", 1)[1].split() for ln in info.splitlines() if ln.startswith("flags")), []
    )
    isa = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2"
    return f"{name or platform.machine()}, {isa}"


def spread(xs, keys) -> dict:
    """`{key: {"median", "min", "max"}}` of the measurements `xs` (dicts) for each key."""
    import statistics

    return {
        k: {
            "median": statistics.median(x[k] for x in xs),
            "min": min(x[k] for x in xs),
            "max": max(x[k] for x in xs),
        }
        for k in keys
    }


def fresh_process_result(script: str, worker_args, threads: int, xla_flags: str = "") -> dict:
    """Run `script --worker ARGS` in a fresh process (no compilation cache, so its first call
    compiles; `threads` XLA intra-op and BLAS threads) and return the JSON dict it prints on
    its `RESULT ` line, with the load average before and after."""
    import json
    import os
    import subprocess
    import sys

    e = dict(os.environ)
    multi = "true" if threads > 1 else "false"
    e["XLA_FLAGS"] = f"--xla_cpu_multi_thread_eigen={multi} {xla_flags}".strip()
    e["OPENBLAS_NUM_THREADS"] = str(threads)
    e.pop("JAX_COMPILATION_CACHE_DIR", None)  # every first call compiles
    cmd = [sys.executable, os.path.abspath(script), "--worker", *map(str, worker_args)]
    load = os.getloadavg()[0]
    out = subprocess.run(cmd, capture_output=True, text=True, env=e, timeout=1800)
    if out.returncode:
        raise RuntimeError(f"{' '.join(map(str, worker_args))}: {out.stderr[-2000:]}")
    res = json.loads(next(ln for ln in out.stdout.splitlines() if ln.startswith("RESULT "))[7:])
    res["load_before"], res["load_after"] = load, os.getloadavg()[0]
    return res


def interleaved_rounds(cases, variants, rounds: int, measure, describe) -> dict:
    """`{case name: {variant: [result of each round]}}`: every case under every variant once a
    round, the variants' order reversed every other round; `measure(case, variant)` gives one
    result, `describe(result)` the text printed after it."""
    runs = {c[0]: {v: [] for v in variants} for c in cases}
    for r in range(rounds):
        for case in cases:
            order = list(variants) if r % 2 == 0 else list(variants)[::-1]
            for v in order:
                res = measure(case, v)
                runs[case[0]][v].append(res)
                print(f"round {r + 1} {case[0]:18s} {v:16s} {describe(res)}", flush=True)
    return runs


def write_results(path: str, out: dict, table: str) -> None:
    """Write `out` as JSON to `path` atomically, then print its table and where it went."""
    import json

    from jaxcons._io import atomic_write_bytes

    atomic_write_bytes(path, (json.dumps(out, indent=1) + "\n").encode())
    print(table)
    print(f"wrote {path}")


@dataclasses.dataclass(frozen=True)
class Case:
    """One Monte Carlo problem: graph, model, step size, initial state, size.

    `kind` is `"iid"` (every edge on with probability `q` each step) or `"markov"` (per edge a
    two-state chain, on -> off with probability `p`, off -> on with `q`, stationary start).
    """

    name: str
    graph: str  # a `jaxcons.from_spec` spec
    n: int
    edges: tuple  # ((src, dst), ...)
    kind: str
    q: float
    p: float | None
    tau: float
    x0: np.ndarray  # float64 (n,)
    paths: int
    steps: int

    @property
    def src(self) -> np.ndarray:
        return np.array([e[0] for e in self.edges], np.int64)

    @property
    def dst(self) -> np.ndarray:
        return np.array([e[1] for e in self.edges], np.int64)

    def csr_in(self):
        """`(indptr, eidx)`: the in-edges of node `i` are `eidx[indptr[i]:indptr[i+1]]`."""
        dst = self.dst
        eidx = np.argsort(dst, kind="stable").astype(np.int64)
        indptr = np.concatenate([[0], np.cumsum(np.bincount(dst, minlength=self.n))])
        return indptr.astype(np.int64), eidx

    def thresholds(self):
        """uint32 thresholds `floor(prob 2^32)` (as uint64, 2^32 = always):
        `(t_init, t_on, t_off)`: the first draw, and then the on-probability given on / off."""
        if self.kind == "iid":
            t = thr32(self.q)
            return t, t, t
        p, q = self.p, self.q
        return thr32(q / (p + q)), thr32(1.0 - p), thr32(q)

    def with_size(self, paths=None, steps=None) -> Case:
        return dataclasses.replace(
            self,
            paths=self.paths if paths is None else int(paths),
            steps=self.steps if steps is None else int(steps),
        )


def thr32(prob: float) -> np.uint64:
    """`floor(prob 2^32)` as uint64 (`2^32` for prob >= 1: the comparison `w < t` always holds)."""
    if prob >= 1.0:
        return np.uint64(2**32)
    return np.uint64(int(np.floor(max(prob, 0.0) * 2.0**32)))


def _paper4_edges():
    return ((0, 1), (1, 2), (2, 1), (2, 3))


def make_case(name: str) -> Case:
    """(a) paper4 i.i.d. q=0.5; (am) paper4 Markov p=0.6 q=0.9 (both tau=1, x0=[5,2,1,1],
    10^6 paths x 50 steps); (b) cycle:32 i.i.d. q=0.6, tau=1, x0 = 0..31, 10^5 paths x 200 steps."""
    if name in ("a", "am"):
        common = dict(
            graph="paper4",
            n=4,
            edges=_paper4_edges(),
            tau=1.0,
            x0=np.array([5.0, 2.0, 1.0, 1.0]),
            paths=10**6,
            steps=50,
        )
        if name == "a":
            return Case(name=name, kind="iid", q=0.5, p=None, **common)
        return Case(name=name, kind="markov", q=0.9, p=0.6, **common)
    if name == "b":
        n = 32
        return Case(
            name=name,
            graph="cycle:32",
            n=n,
            edges=tuple((i, (i + 1) % n) for i in range(n)),
            kind="iid",
            q=0.6,
            p=None,
            tau=1.0,
            x0=np.arange(n, dtype=np.float64),
            paths=10**5,
            steps=200,
        )
    raise ValueError(f"unknown case {name!r} (a, am, b)")
