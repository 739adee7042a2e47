"""Compile time of the XLA array layout, with the xoshiro128++ words written out or looped.

The plain estimator's XLA program (`kernel="xla"`) keeps a graph of more than 64 edges in
arrays: one `(words, T)` array of random words per step. Its xoshiro128++ generator writes the
step's words out one after another up to `rng_xoshiro.UNROLL_WORDS` words and runs a `lax.scan`
past it (the same words either way: `tests/test_arrays_layout.py`). This benchmark times the
first call (compilation included) for graphs of 65 to a few hundred edges, where a step needs
more than 8 and at most 64 words, with the library's bound ("now") beside every word written
out (`UNROLL_WORDS = 64`, "all written out"), in a fresh process per measurement, rounds
interleaved, medians reported; the statistics of the two must be bitwise equal (checked).

    python benchmarks/compile_layout.py [--rounds 3] [--threads 1]
    python benchmarks/compile_layout.py --markdown benchmarks/results/compile_layout.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from peers.common import (  # noqa: E402
    fresh_process_result,
    interleaved_rounds,
    processor,
    spread,
    write_results,
)

#: (name, graph spec, model): graphs whose array layout needs 9 to 64 words per step (i.i.d.
#: links: four edges per word; Markov: two), and one past 64 (both variants loop: a control)
CASES = [
    ("cycle:100 iid", "cycle:100", "iid"),
    ("cycle:100 markov", "cycle:100", "markov"),
    ("cycle:200 iid", "cycle:200", "iid"),
    ("er:30:0.1 markov", "er:30:0.1:1", "markov"),
    ("er:60:0.07 iid", "er:60:0.07:1", "iid"),
    ("cycle:200 markov", "cycle:200", "markov"),
]
VARIANTS = {"now": None, "all written out": 64}
PATHS, STEPS = 2500, 20

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
ap.add_argument("--threads", type=int, default=1, help="XLA intra-op threads (both variants)")
ap.add_argument("--cases", default=None, help="comma-separated subset of the case names")
ap.add_argument("--out", default=os.path.join(HERE, "results", "compile_layout.json"))
ap.add_argument("--markdown", metavar="JSON", help="print the README table from a results file")
ap.add_argument("--worker", nargs=3, metavar=("SPEC", "MODEL", "UNROLL"), help=argparse.SUPPRESS)


def worker(spec: str, model: str, unroll: str) -> dict:
    """One first call in this fresh process: wall and CPU time, the layout and words per step."""
    import numpy as np

    import jaxcons as jc
    from jaxcons._engine import rng_xoshiro

    if unroll != "none":
        rng_xoshiro.UNROLL_WORDS = int(unroll)  # read while tracing: set before the first call
    g = jc.from_spec(spec)
    m = jc.IIDModel(g, 0.8) if model == "iid" else jc.MarkovModel(g, 0.3, 0.8)
    x0 = np.arange(g.n, dtype=np.float64) / g.n
    tau = 0.5 / float(g.in_degree().max())
    kw = dict(paths=PATHS, steps=STEPS, estimator="plain", exact="off", progress=False)
    t, c = time.perf_counter(), time.process_time()
    r = jc.simulate(m, tau, x0, seed=1, kernel="xla", **kw)
    first_s, first_cpu_s = time.perf_counter() - t, time.process_time() - c
    return {
        "n": g.n,
        "edges": g.num_edges,
        "words_per_step": int(m.words_per_step),
        "unroll_words": rng_xoshiro.UNROLL_WORDS,
        "first_s": first_s,
        "first_cpu_s": first_cpu_s,
        "layout": r.metadata["layout"],
        "rng": r.metadata["rng"],
        "kernel": r.metadata["kernel"],
        # the statistics, to check that both variants ran the same paths
        "digest": float(np.sum(r.mean_X2) + np.sum(r.mean_d2) + np.sum(r.mean_X)),
    }


def measure(spec, model, unroll, threads):
    arg = "none" if unroll is None else str(unroll)
    return fresh_process_result(__file__, (spec, model, arg), threads)


def markdown(results) -> str:
    lines = [
        "| graph | edges | words per step | first call CPU s, now | all written out | ratio |",
        "|---|---|---|---|---|---|",
    ]
    for name, c in results["cases"].items():
        a, b = (c[v]["first_cpu_s"]["median"] for v in VARIANTS)
        lines.append(
            f"| {name} | {c['edges']} | {c['words_per_step']} | {a:.1f} | {b:.1f} | "
            f"{c['ratio_median']:.2f} |"
        )
    return "\n".join(lines)


def main(args):
    import jax

    cases = [c for c in CASES if args.cases is None or c[0] in args.cases.split(",")]
    runs = interleaved_rounds(
        cases,
        VARIANTS,
        args.rounds,
        lambda c, v: measure(c[1], c[2], VARIANTS[v], args.threads),
        lambda res: (
            f"{res['words_per_step']:3d} words/step first call {res['first_s']:.2f} s wall, "
            f"{res['first_cpu_s']:.2f} CPU s (load {res['load_before']:.1f})"
        ),
    )
    out = {
        "benchmark": "compile_layout",
        "rounds": args.rounds,
        "threads": args.threads,
        "paths": PATHS,
        "steps": STEPS,
        "model": "IIDModel q=0.8 / MarkovModel p=0.3 q=0.8, tau = 0.5 / max in-degree, float32, "
        "plain estimator, kernel='xla', rng xoshiro128++ (the plain default)",
        "machine": {
            "processor": processor(),
            "python": platform.python_version(),
            "jax": jax.__version__,
        },
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cases": {},
    }
    for name, spec, model in cases:
        rs = runs[name]
        first = rs["now"][0]
        digests = {x["digest"] for v in VARIANTS for x in rs[v]}
        if len(digests) != 1:
            raise SystemExit(f"{name}: the variants' statistics differ: {sorted(digests)}")
        c = {"spec": spec, "model": model, "n": first["n"], "edges": first["edges"]}
        c["words_per_step"] = first["words_per_step"]
        c["layout"], c["rng"], c["kernel"] = first["layout"], first["rng"], first["kernel"]
        for v in VARIANTS:
            c[v] = spread(rs[v], ("first_s", "first_cpu_s"))
            c[v]["unroll_words"] = rs[v][0]["unroll_words"]
            c[v]["rounds"] = rs[v]
        ratios = [
            b["first_cpu_s"] / a["first_cpu_s"]
            for a, b in zip(rs["now"], rs["all written out"], strict=True)
        ]
        c["ratio_median"] = statistics.median(ratios)  # CPU s, all written out / now
        out["cases"][name] = c
    write_results(args.out, out, markdown(out))


if __name__ == "__main__":
    a = ap.parse_args()
    if a.worker:
        print("RESULT " + json.dumps(worker(*a.worker)), flush=True)
    elif a.markdown:
        with open(a.markdown) as f:
            print(markdown(json.load(f)))
    else:
        main(a)
