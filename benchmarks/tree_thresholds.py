"""Benchmark: thresholds, radii and gradients of networks that are not strongly connected.

On a directed tree or a hierarchy (one source component, single nodes downstream) the
analysis is taken block by block under `method="auto"`: each node's block in closed form
(i.i.d.) or on the modes of its own in-edges (Markov), the source component on its own. This
script times that path against the whole operator on the same model, in the same run:

- `tau_dagger`: `auto` (blocks) against `method="newton"` (the whole operator: the sparse
  forward operator for i.i.d., the compiled `2^|E| N^2` operator for Markov);
- `spectral_radius` at `0.9 tau_dagger`: `auto` (blocks) against `method="arnoldi"`;
- `threshold_gradient`: `auto` (blocks) against `method="newton"` (the value compared: the sum
  of the derivatives in the weights).

The graphs are random directed trees (every node listens to one earlier node, weights uniform
on [0.5, 1.5], q uniform on [0.3, 0.9], Markov p = 0.3), seeded by their size; with
`--family clusters`, a leader 2-cycle feeding `n` directed 3-cycles (one edge from a leader
node into each; components of several nodes downstream, each taken by its grounded block;
the same laws). Every case runs
in a fresh process under a time cap, so compilation is included; the two paths of a case
alternate over `--rounds` rounds and the medians are reported, with both answers and their
difference. A whole-operator case that does not fit in memory is recorded as refused, with
the memory it asked for.

    python benchmarks/tree_thresholds.py            # writes benchmarks/results/tree_thresholds.json
    python benchmarks/tree_thresholds.py --family clusters   # results/cluster_thresholds.json
    python benchmarks/tree_thresholds.py --quick    # two small sizes, one round
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = {
    "tree": os.path.join(HERE, "results", "tree_thresholds.json"),
    "clusters": os.path.join(HERE, "results", "cluster_thresholds.json"),
}
WHOLE = {"tau_dagger": "newton", "spectral_radius": "arnoldi", "threshold_gradient": "newton"}


def _edges(family: str, n: int) -> tuple[int, list]:
    """`(nodes, edges)` of the family's graph of size `n` (seeded by `n`)."""
    import numpy as np

    if family == "tree":
        rng = np.random.default_rng(n)
        return n, [(int(rng.integers(0, v)), v) for v in range(1, n)]
    edges = [(0, 1), (1, 0)]
    for c in range(n):  # leader node c % 2 feeds the cycle a -> b -> d -> a
        a, b, d = 2 + 3 * c, 3 + 3 * c, 4 + 3 * c
        edges += [(c % 2, a), (a, b), (b, d), (d, a)]
    return 2 + 3 * n, edges


def _model(kind: str, n: int, family: str = "tree"):
    import numpy as np

    import jaxcons as jc

    nodes, edges = _edges(family, n)
    rng = np.random.default_rng(n)
    g = jc.Graph(nodes, edges, weights=rng.uniform(0.5, 1.5, len(edges)))
    q = rng.uniform(0.3, 0.9, len(edges))
    return jc.IIDModel(g, q) if kind == "iid" else jc.MarkovModel(g, p=0.3, q=q)


def run_case(spec: dict) -> dict:
    """One call in this process: `{"value", "seconds", "method"}`."""
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 parameters, as an application sets

    import jaxcons as jc

    m = _model(spec["kind"], spec["n"], spec.get("family", "tree"))
    what, method = spec["what"], spec["method"]
    t0 = time.perf_counter()
    if what == "tau_dagger":
        r = jc.tau_dagger(m, method=method)
        value, ran = r.tau, r.method
    elif what == "spectral_radius":
        tau = 0.9 * jc.tau_dagger(m).tau
        t0 = time.perf_counter()
        r = jc.spectral_radius(m, tau, method=method)
        value, ran = r.rho, r.method
    else:
        r = jc.threshold_gradient(m, method=method)
        # the weights always move it (a node of one in-edge: 2 / a_e, whatever its q); the
        # derivative's path is the threshold's
        value, ran = float(r.d_weights.sum()), jc.tau_dagger(m, method=method).method
    return {"value": value, "seconds": time.perf_counter() - t0, "method": ran}


def spawn(spec: dict, timeout: float) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--case", json.dumps(spec)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "seconds": timeout}
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or [""])[-1]
        status = "refused" if "ProblemTooLargeError" in last else "error"
        return {"status": status, "error": last[:400]}
    return dict(json.loads(p.stdout.strip().splitlines()[-1]), status="ok")


def _write_atomic(path: str, obj) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1)
        fh.write("\n")
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="two small sizes, one round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--family", choices=tuple(OUT), default="tree")
    ap.add_argument("--out", default=None, help="default: results/<family>_thresholds.json")
    args = ap.parse_args(argv)
    if args.case:
        print(json.dumps(run_case(json.loads(args.case))))
        return 0
    out = args.out or OUT[args.family]
    calls = dict(WHOLE)
    if args.family == "tree":
        sizes = {"iid": (30, 300, 1000), "markov": (9, 11, 13, 40, 300)}
    else:  # n clusters
        sizes = {"iid": (10, 40, 100), "markov": (2, 5, 20)}
    rounds = args.rounds
    if args.quick:
        sizes = {k: v[:1] for k, v in sizes.items()}
        rounds = 1
    rows = []
    meta = dict(
        python=platform.python_version(),
        machine=platform.machine(),
        cpus=os.cpu_count(),
        load_average_at_start=list(os.getloadavg()),
        date=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        rounds=rounds,
        timeout_s=args.timeout,
        graphs=(
            "random directed trees, seeded by their size"
            if args.family == "tree"
            else "a leader 2-cycle feeding n directed 3-cycles, seeded by n"
        )
        + " (see the module doc)",
    )
    head = ("kind", "n", "call", "blocks s", "whole s", "ratio")
    print("{:6s} {:>5s} {:18s} {:>9s} {:>9s} {:>7s}  diff".format(*head))
    for kind, ns in sizes.items():
        for n in ns:
            for what, whole in calls.items():
                recs = {"auto": [], whole: []}
                for _ in range(rounds):  # the two paths alternate
                    for method in recs:
                        if recs[method] and recs[method][-1]["status"] != "ok":
                            continue  # refused or timed out once: not again
                        spec = {"kind": kind, "n": n, "what": what, "method": method,
                                "family": args.family}  # fmt: skip
                        recs[method].append(spawn(spec, args.timeout))
                nodes, edges = _edges(args.family, n)
                row = {"kind": kind, "n": n, "nodes": nodes, "num_edges": len(edges), "call": what}
                for label, method in (("blocks", "auto"), ("whole", whole)):
                    ok = [r for r in recs[method] if r["status"] == "ok"]
                    row[f"{label}_method"] = method
                    if ok:
                        row[f"{label}_seconds"] = statistics.median(r["seconds"] for r in ok)
                        row[f"{label}_value"] = ok[0]["value"]
                        row[f"{label}_ran"] = ok[0]["method"]
                    else:
                        row[f"{label}_status"] = recs[method][-1]["status"]
                        row[f"{label}_error"] = recs[method][-1].get("error")
                if "blocks_value" in row and "whole_value" in row:
                    a, b = row["blocks_value"], row["whole_value"]
                    row["rel_diff"] = abs(a - b) / max(abs(a), abs(b), 1e-300)
                rows.append(row)
                b = row.get("blocks_seconds")
                w = row.get("whole_seconds")
                ratio = f"{w / b:7.1f}" if b and w else "      -"
                bs = f"{b:9.3f}" if b is not None else f"{row.get('blocks_status', '-'):>9s}"
                ws = f"{w:9.3f}" if w is not None else f"{row.get('whole_status', '-'):>9s}"
                diff = f"{row['rel_diff']:.1e}" if "rel_diff" in row else "-"
                print(f"{kind:6s} {n:5d} {what:18s} {bs} {ws} {ratio}  {diff}", flush=True)
                _write_atomic(out, {"meta": meta, "rows": rows})
    meta["load_average_at_end"] = list(os.getloadavg())
    _write_atomic(out, {"meta": meta, "rows": rows})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
