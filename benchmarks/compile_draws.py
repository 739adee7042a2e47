"""First-call time of the plain XLA program with the draw thresholds as host tables or computed
inside the program.

The models' edge draws compare each step's random words with uint32 thresholds that depend on
the parameters only. `simulate` computes them once on the host (`model.draw_tables()`) and hands
them to the program ("host tables"); without them ("in the program"), the program computes them
from the parameters, one small float64 kernel per group and law, which XLA compiles one by one.
This benchmark times the first call (compilation included) of the written-out program
(`kernel="xla"`, graphs of up to 64 edges) for i.i.d. and Markov links, in a fresh process per
measurement, rounds interleaved, medians reported, beside the number of fused kernels in the
optimized program (a count that does not vary from run to run); the statistics of the two must
be bitwise equal (checked).

    python benchmarks/compile_draws.py [--rounds 3] [--threads 1]
    python benchmarks/compile_draws.py --markdown benchmarks/results/compile_draws.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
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

#: (name, graph spec, model): the paper's graph, a cycle and a random graph, both link models
CASES = [
    ("paper4 iid", "paper4", "iid"),
    ("paper4 markov", "paper4", "markov"),
    ("cycle:8 markov", "cycle:8", "markov"),
    ("er:12:0.3 iid", "er:12:0.3:1", "iid"),
    ("er:12:0.3 markov", "er:12:0.3:1", "markov"),
]
VARIANTS = {"host tables": "host", "in the program": "traced"}
PATHS, STEPS = 4096, 50

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
ap.add_argument("--threads", type=int, default=1, help="XLA intra-op threads (both variants)")
ap.add_argument("--cases", default=None, help="comma-separated subset of the case names")
ap.add_argument("--out", default=os.path.join(HERE, "results", "compile_draws.json"))
ap.add_argument("--markdown", metavar="JSON", help="print the README table from a results file")
ap.add_argument("--worker", nargs=3, metavar=("SPEC", "MODEL", "TABLES"), help=argparse.SUPPRESS)


def worker(spec: str, model: str, tables: str) -> dict:
    """One first call in this fresh process: wall and CPU time, the layout and the program."""
    import numpy as np

    import jaxcons as jc

    g = jc.from_spec(spec)
    cls = jc.IIDModel if model == "iid" else jc.MarkovModel
    if tables == "traced":  # a model without host tables: the thresholds in the program
        cls.draw_tables = lambda self, traced=False: None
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
        "draw_group": int(m.draw_group),
        "first_s": first_s,
        "first_cpu_s": first_cpu_s,
        "layout": r.metadata["layout"],
        "rng": r.metadata["rng"],
        "kernel": r.metadata["kernel"],
        # the statistics, to check that both variants ran the same paths
        "digest": float(np.sum(r.mean_X2) + np.sum(r.mean_d2) + np.sum(r.mean_X)),
    }


def measure(spec, model, tables, threads, dump=None):
    # dump: an untimed run that writes the optimized program, to count its kernels
    flags = f"--xla_dump_to={dump} --xla_dump_hlo_module_re=.*_device_run.*" if dump else ""
    return fresh_process_result(__file__, (spec, model, tables), threads, flags)


def count_fusions(spec, model, tables, threads) -> int:
    """The fused kernels XLA compiles for the engine's program (one LLVM module each): the
    deterministic side of the compile time."""
    with tempfile.TemporaryDirectory() as d:
        measure(spec, model, tables, threads, dump=d)
        names = [f for f in os.listdir(d) if f.endswith("after_optimizations.txt")]
        text = max((open(os.path.join(d, f)).read() for f in names), key=len)
    return text.count(" fusion(")


def markdown(results) -> str:
    lines = [
        "| graph | edges | draw group | kernels, host tables | in the program "
        "| first call CPU s, host tables | in the program | ratio |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, c in results["cases"].items():
        a, b = (c[v]["first_cpu_s"]["median"] for v in VARIANTS)
        fa, fb = (c[v]["fusions"] for v in VARIANTS)
        lines.append(
            f"| {name} | {c['edges']} | {c['draw_group']} | {fa} | {fb} | {a:.2f} | {b:.2f} | "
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
            f"first call {res['first_s']:.2f} s wall, {res['first_cpu_s']:.2f} CPU s "
            f"(load {res['load_before']:.1f})"
        ),
    )
    out = {
        "benchmark": "compile_draws",
        "rounds": args.rounds,
        "threads": args.threads,
        "paths": PATHS,
        "steps": STEPS,
        "model": "IIDModel q=0.8 / MarkovModel p=0.3 q=0.8, tau = 0.5 / max in-degree, float32, "
        "plain estimator, kernel='xla' (written-out layout), rng xoshiro128++ (the plain default)",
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
        first = rs["host tables"][0]
        digests = {x["digest"] for v in VARIANTS for x in rs[v]}
        if len(digests) != 1:
            raise SystemExit(f"{name}: the variants' statistics differ: {sorted(digests)}")
        c = {"spec": spec, "model": model, "n": first["n"], "edges": first["edges"]}
        c["draw_group"] = first["draw_group"]
        c["layout"], c["rng"], c["kernel"] = first["layout"], first["rng"], first["kernel"]
        for v in VARIANTS:
            c[v] = spread(rs[v], ("first_s", "first_cpu_s"))
            c[v]["fusions"] = count_fusions(spec, model, VARIANTS[v], args.threads)
            c[v]["rounds"] = rs[v]
        ratios = [
            b["first_cpu_s"] / a["first_cpu_s"]
            for a, b in zip(rs["host tables"], rs["in the program"], strict=True)
        ]
        c["ratio_median"] = statistics.median(ratios)  # CPU s, in the program / host tables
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
