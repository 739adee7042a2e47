"""Graph inputs at scale: building families and reading edge-list files, against the previous
edge-by-edge construction measured in the same run.

For each case the wall time (first call) and the peak traced host memory (tracemalloc, NumPy's
and Python's allocations, second call) of `jaxcons.from_spec(spec)` or
`jaxcons.Graph.from_file(path)`, and of the baseline: the Python-loop constructor (a tuple per
edge, a dict of seen pairs) that `Graph` used before, fed by the loop families and, for
`er:N:P:SEED`, the dense `N x N` draw. The new graphs build their `Graph.edges` tuple only when it
is read (not in these figures); the baseline always built it. Baselines are skipped above
`--baseline-max-edges` edges or, for `er`, above `--baseline-max-dense` nodes.

    python benchmarks/graph_inputs.py     # the table; benchmarks/results/graph_inputs.json

Writes `benchmarks/results/graph_inputs.json` (atomically) and prints a table.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import tempfile
import time
import tracemalloc

import numpy as np

import jaxcons as jc
from jaxcons._io import atomic_write_bytes

HERE = os.path.dirname(os.path.abspath(__file__))


def old_graph_edges(n, edges):
    """The previous constructor's validation: a tuple per edge, checked one by one."""
    out, seen = [], {}
    for idx, e in enumerate(edges):
        j, i = e
        for v in (j, i):
            if isinstance(v, bool) or not float(v).is_integer():
                raise ValueError(idx)
        j, i = int(j), int(i)
        if not (0 <= j < n and 0 <= i < n) or j == i or (j, i) in seen:
            raise ValueError(idx)
        seen[(j, i)] = idx
        out.append((j, i))
    return tuple(out)


def old_family(spec):
    name, *a = spec.split(":")
    n = int(a[0])
    if name == "cycle":
        return old_graph_edges(n, [(i, (i + 1) % n) for i in range(n)])
    if name == "complete":
        return old_graph_edges(n, [(j, i) for j in range(n) for i in range(n) if i != j])
    if name == "er":
        p, seed = float(a[1]), int(a[2])
        rng = np.random.default_rng(seed)
        off = ~np.eye(n, dtype=bool)
        while True:
            mask = (rng.random((n, n)) < p) & off
            dst, src = np.nonzero(mask)
            order = np.lexsort((dst, src))
            edges = old_graph_edges(n, [(int(src[k]), int(dst[k])) for k in order])
            if jc.Graph(n, edges).has_spanning_tree():
                return edges
    raise ValueError(spec)


def measure(fn):
    """`(result, seconds, peak bytes)`: timed in a first call, the memory traced in a second
    (tracing slows Python allocations, so it would distort the loop baselines' times)."""
    gc.collect()
    t0 = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - t0
    del out
    gc.collect()
    tracemalloc.start()
    try:
        out = fn()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return out, seconds, peak


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(HERE, "results", "graph_inputs.json"))
    ap.add_argument("--baseline-max-edges", type=int, default=1_100_000)
    ap.add_argument("--baseline-max-dense", type=int, default=4096)
    args = ap.parse_args()

    specs = [
        "cycle:100000",
        "cycle:1000000",
        "complete:1000",
        "er:1000:0.01:1",
        "er:8000:0.002:1",
        "er:40000:0.0005:1",
        "rgg:20000:0.02:1",
    ]
    rows = []
    for spec in specs:
        g, sec, peak = measure(lambda s=spec: jc.from_spec(s))
        row = {"case": spec, "edges": g.num_edges, "seconds": sec, "peak_bytes": peak}
        name, *a = spec.split(":")
        dense_ok = name != "er" or int(a[0]) <= args.baseline_max_dense
        if (
            name in ("cycle", "complete", "er")
            and g.num_edges <= args.baseline_max_edges
            and dense_ok
        ):
            edges, bsec, bpeak = measure(lambda s=spec: old_family(s))
            if name != "er" or int(a[0]) <= 4096:  # the dense draw is kept there: same graph
                assert edges == g.edges, spec
            row.update(baseline_seconds=bsec, baseline_peak_bytes=bpeak)
        rows.append(row)
    with tempfile.TemporaryDirectory() as tmp:
        g = jc.from_spec("er:40000:0.0005:1")
        src, dst = g.src.tolist(), g.dst.tolist()
        csv = os.path.join(tmp, "g.csv")
        with open(csv, "w") as fh:
            fh.write(
                "src,dst\n" + "\n".join(f"{s},{d}" for s, d in zip(src, dst, strict=True)) + "\n"
            )
        js = os.path.join(tmp, "g.json")
        with open(js, "w") as fh:
            json.dump([[s, d] for s, d in zip(src, dst, strict=True)], fh)
        for path, kind in ((csv, "csv"), (js, "json")):
            h, sec, peak = measure(lambda p=path: jc.Graph.from_file(p))
            assert h.edges == g.edges
            row = {"case": f"file {kind} (er:40000:0.0005:1)", "edges": h.num_edges}
            row.update(seconds=sec, peak_bytes=peak)

            def old_read(p=path, kind=kind):
                if kind == "csv":
                    import csv as csvmod

                    with open(p) as fh:
                        pairs = [(int(r[0]), int(r[1])) for r in list(csvmod.reader(fh))[1:]]
                else:
                    with open(p) as fh:
                        pairs = [tuple(e) for e in json.load(fh)]
                return old_graph_edges(g.n, pairs)

            _, bsec, bpeak = measure(old_read)
            row.update(baseline_seconds=bsec, baseline_peak_bytes=bpeak)
            rows.append(row)

    print(f"{'case':<34} {'edges':>10} {'s':>8} {'MiB':>8} {'base s':>8} {'base MiB':>9}")
    for r in rows:
        b = r.get("baseline_seconds")
        bm = r.get("baseline_peak_bytes")
        print(
            f"{r['case']:<34} {r['edges']:>10,} {r['seconds']:>8.3f} "
            f"{r['peak_bytes'] / 2**20:>8.1f} "
            + (f"{b:>8.3f} {bm / 2**20:>9.1f}" if b is not None else f"{'-':>8} {'-':>9}")
        )
    doc = {
        "benchmark": "graph_inputs",
        "jaxcons": jc.__version__,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "rows": rows,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    atomic_write_bytes(args.out, (json.dumps(doc, indent=1) + "\n").encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
