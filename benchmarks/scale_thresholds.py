"""Benchmark: mean-square threshold time against the graph size, new method against the old.

- i.i.d. `tau_dagger`, `cycle:N` and `er:N:P:1` (q = 0.8, or `--q`; the rows record it, rows
  without `q` have 0.8): the default `method="auto"` (the Fourier reduction on a circulant
  network such as a cycle; geneig, `1 / rho(A^{-1}B)` with one real Schur factorisation, for
  small graphs and graphs of large hop radius; the Newton root find on the sparse forward
  operator for the others; the row's `result_method` says which ran), against the default of
  an earlier source tree (`--baseline-src`: its `auto`) or, without one, against
  `method="geneig"` of this tree, in the same run. Every i.i.d. case records its progress reports.
- Markov `tilde_tau_dagger`, directed `cycle:N` (p = 0.3, q = 0.8): the default `newton`
  (compiled float64 operator in grounded coordinates, safeguarded Newton / secant steps, the
  first slope from the i.i.d. model), with `--baseline-src` also an earlier tree's `newton`
  (the rows `newton-baseline`), and the old default `brent` (per-edge NumPy operator, ARPACK,
  Brent) up to `--old-markov-max` edges, all with the default monotonicity scan.

Every case runs in its own subprocess under a time cap (`timeout`), so the first call's
compilation is included and the peak memory (`peak_rss_mb`) is per case. The answers of the
two methods are compared (`rel_diff`). `run(...)` returns the results as a dict (called by the
scale benchmark); the main writes `benchmarks/results/scale_thresholds.json` atomically and
prints a table (the JSON is rewritten after every case, with the load average: the
machine may be shared, so compare a method only with its baseline measured in the same run).

    python benchmarks/scale_thresholds.py                  # the default sizes
    python benchmarks/scale_thresholds.py --quick          # small sizes only
    python benchmarks/scale_thresholds.py --markov 12,14,16 --iid-cycle 500,1000,2000
    python benchmarks/scale_thresholds.py --markov 12,14,16 --no-er --iid-cycle '' \
        --old-markov-max 0 --baseline-src /path/to/old/checkout/src --out /tmp/t.json
    python benchmarks/scale_thresholds.py --markov '' --iid-cycle 2000 --er 1000:0.009,3000:0.003 \
        --baseline-src /path/to/old/checkout/src --merge   # i.i.d. rows only, the rest kept

`--merge` replaces only the rows of the kinds this run measures (`iid`, `markov`) in the
existing JSON and keeps the others, with the `meta` of their run under `meta["kept"][kind]`.
`--combine A.json B.json` writes the rows of separate runs (each written with its own
`--out`) into `--out`, keeping the existing rows of graphs neither run measured (`kept`).

A Markov `newton` case records its progress reports (`progress`: elapsed seconds and the
estimated seconds left, per report), so the estimate can be compared with the real end.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "results", "scale_thresholds.json")


def run_case(spec: dict) -> dict:
    """One threshold solve (in this process); returns its record."""
    import numpy as np

    import jaxcons as jc

    kind, fam, n, method = spec["kind"], spec["family"], spec["n"], spec["method"]
    if fam == "cycle":
        g = jc.cycle(n)
    else:
        g = jc.erdos_renyi(n, spec["p"], 1)
    extra = {}
    t0 = time.perf_counter()
    if kind == "iid":
        m = jc.IIDModel(g, spec.get("q", 0.8))
        seen = []
        if method == "geneig-noverify":
            r = jc.tau_dagger(m, method="geneig", verify=False, progress=seen.append)
        else:  # "auto", "auto-baseline" (the baseline tree's default), "geneig", "newton"
            name = "auto" if method.startswith("auto") else method
            r = jc.tau_dagger(m, method=name, progress=seen.append)
        extra["progress"] = [
            [round(x.elapsed, 2), None if x.remaining is None else round(x.remaining, 2)]
            for x in seen
        ]
        extra["result_method"] = r.method
    else:
        m = jc.MarkovModel(g, p=0.3, q=0.8)
        if method.startswith("newton"):  # the progress reports: elapsed against the estimate
            seen = []
            r = jc.tau_dagger(m, method="newton", progress=seen.append)
            extra["progress"] = [
                [round(x.elapsed, 2), None if x.remaining is None else round(x.remaining, 2)]
                for x in seen
            ]
        else:
            r = jc.tau_dagger(m, method=method)
    wall = time.perf_counter() - t0
    return dict(
        spec,
        **extra,
        num_edges=g.num_edges,
        tau=r.tau,
        bracket=list(r.bracket),
        rho_at_bracket=[None if np.isnan(x) else x for x in r.rho_at_bracket],
        evaluations=r.evaluations,
        applications=r.iterations,
        seconds=wall,
        cpu_seconds=time.process_time(),
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    )


def spawn(spec: dict, timeout: float) -> dict:
    """Run one case in a fresh process; `spec["src"]` (the baseline) puts another source tree
    of the package first on the import path."""
    cmd = [sys.executable, os.path.abspath(__file__), "--case", json.dumps(spec)]
    env = dict(os.environ)
    if spec.get("src"):
        env["PYTHONPATH"] = os.pathsep.join(x for x in (spec["src"], env.get("PYTHONPATH")) if x)
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return dict(spec, status="timeout", seconds=timeout)
    if p.returncode != 0:
        return dict(spec, status="error", error=p.stderr.strip().splitlines()[-1:], seconds=0.0)
    rec = json.loads(p.stdout.strip().splitlines()[-1])
    rec["status"] = "ok"
    rec["process_seconds"] = time.perf_counter() - t0
    return rec


def run(
    markov=(8, 10, 12, 14, 16),
    iid_cycle=(250, 500, 1000, 2000),
    iid_er=((1000, 0.009), (2000, 0.0045), (3000, 0.003)),
    old_markov_max: int = 14,
    timeout: float = 600.0,
    progress=print,
    on_case=None,
    baseline_src: str | None = None,
    labels: dict | None = None,
    q: float = 0.8,
) -> dict:
    """Time the thresholds; returns `{"cases": [...], "meta": {...}}`.

    `old_markov_max`: the largest Markov cycle on which the old `brent` baseline is also run;
    `baseline_src`: a source tree of an earlier version of the package (its `src` folder):
    each Markov cycle is also solved by that version's `newton`, in the same run;
    `on_case(doc)` is called with the results so far after every case (the main writes them,
    so a run cut short keeps what it measured).
    """
    cases = []
    meta = dict(
        python=platform.python_version(),
        machine=platform.machine(),
        cpus=os.cpu_count(),
        load_average_at_start=list(os.getloadavg()),
        timeout_s=timeout,
        date=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **(labels or {}),
    )

    def one(spec):  # on_case sees a pair's comparison with the next case, and at the end
        rec = spawn(spec, timeout)
        rec["load_average_after"] = list(os.getloadavg())
        cases.append(rec)
        if progress:
            progress(_row(rec))
        if on_case:
            on_case({"cases": cases, "meta": meta})
        return rec

    for n in markov:
        new = one({"kind": "markov", "family": "cycle", "n": n, "method": "newton"})
        if baseline_src:
            spec = {"kind": "markov", "family": "cycle", "n": n, "method": "newton-baseline"}
            old = one(dict(spec, src=os.path.abspath(baseline_src)))
            _compare(new, old)
        if n <= old_markov_max:
            old = one({"kind": "markov", "family": "cycle", "n": n, "method": "brent"})
            _compare(new, old)
    iid = [{"family": "cycle", "n": n, "q": q} for n in iid_cycle]
    iid += [{"family": "er", "n": n, "p": p, "q": q} for n, p in iid_er]
    for g in iid:
        new = one(dict(g, kind="iid", method="auto"))
        if baseline_src:
            old = one(
                dict(g, kind="iid", method="auto-baseline", src=os.path.abspath(baseline_src))
            )
        else:
            old = one(dict(g, kind="iid", method="geneig"))
        _compare(new, old)
    return {"cases": cases, "meta": meta}


def kept_rows(path: str, kinds: set) -> tuple[list, dict]:
    """The rows of the JSON at `path` whose kind is not in `kinds`, and, per kept kind, the
    `meta` of the run that measured it."""
    if not os.path.exists(path):
        return [], {}
    with open(path) as fh:
        old = json.load(fh)
    rows = [c for c in old.get("cases", []) if c.get("kind") not in kinds]
    prev = dict(old.get("meta", {}))
    earlier = prev.pop("kept", {})
    meta = {k: earlier.get(k, prev) for k in sorted({c["kind"] for c in rows})}
    return rows, meta


def _key(c: dict) -> tuple:
    q = c.get("q", 0.8) if c.get("kind") == "iid" else None
    return (c.get("kind"), c.get("family"), c.get("n"), c.get("p"), q)


def combine(runs: list, path: str) -> dict:
    """One document from several runs' files (`runs`, written by `--out`) and the existing
    JSON at `path`: every row of the runs (with `run`, its index in `meta["runs"]`), and the
    existing rows of graphs no run measured (each with `kept: true`); `meta["runs"]` holds
    each run's meta, `meta["kept"]` the existing file's meta (the runs whose rows were
    kept)."""
    docs = []
    for r in runs:
        with open(r) as fh:
            docs.append(json.load(fh))
    # each row names its run (the index in meta["runs"]); a graph may be measured by several
    cases = [dict(c, run=i) for i, d in enumerate(docs) for c in d["cases"]]
    for c in cases:  # (again: a run cut short after a pair wrote it before comparing it)
        if "baseline" not in c.get("method", ""):
            old = [
                b
                for b in cases
                if _key(b) == _key(c) and b["run"] == c["run"] and "baseline" in b["method"]
            ]
            if old:
                _compare(c, old[0])
    seen = {_key(c) for c in cases}
    old = {"cases": [], "meta": {}}
    if os.path.exists(path):
        with open(path) as fh:
            old = json.load(fh)
    kept = [dict(c, kept=True) for c in old["cases"] if _key(c) not in seen]
    return {"cases": cases + kept, "meta": {"runs": [d["meta"] for d in docs], "kept": old["meta"]}}


def _compare(new: dict, old: dict) -> None:
    if new.get("status") == old.get("status") == "ok":
        d = abs(new["tau"] - old["tau"]) / old["tau"]
        new["rel_diff_to_baseline"] = old["rel_diff_to_baseline"] = d
        new["speedup"] = old["seconds"] / new["seconds"]
        if new.get("cpu_seconds") and old.get("cpu_seconds"):  # less sensitive to the load
            new["cpu_speedup"] = old["cpu_seconds"] / new["cpu_seconds"]


def _row(r: dict) -> str:
    size = f"{r['family']}:{r['n']}" + (f" q={r['q']:g}" if "q" in r else "")
    if r.get("status") != "ok":
        return f"{r['kind']:6s} {size:12s} {r['method']:16s} {r.get('status')}"
    extra = ""
    if "speedup" in r:
        extra = f"  x{r['speedup']:.2f} vs baseline, rel diff {r['rel_diff_to_baseline']:.1e}"
        if "cpu_speedup" in r:
            extra += f", CPU x{r['cpu_speedup']:.2f}"
    return (
        f"{r['kind']:6s} {size:12s} {r['method']:16s} {r['seconds']:8.2f} s "
        f"{r.get('cpu_seconds', float('nan')):7.1f} cpu s  "
        f"{r['evaluations']:3d} evals {r['applications']:5d} apps  "
        f"{r['peak_rss_mb']:7.0f} MB  tau={r['tau']:.12g}{extra}"
    )


def _ints(text):
    return tuple(int(x) for x in text.split(",") if x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true", help="small sizes only")
    ap.add_argument("--markov", type=_ints, default=None, help="Markov cycle sizes")
    ap.add_argument("--iid-cycle", type=_ints, default=None, help="i.i.d. cycle sizes")
    ap.add_argument("--no-er", action="store_true", help="skip the er graphs")
    ap.add_argument("--er", default=None, help="er graphs as N:P,N:P (default 1000, 2000, 3000)")
    ap.add_argument("--old-markov-max", type=int, default=14)
    ap.add_argument(
        "--baseline-src",
        default=None,
        help="src folder of an earlier version: its Markov newton as the baseline",
    )
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--q", type=float, default=0.8, help="i.i.d. on-probability of every edge")
    ap.add_argument(
        "--tree", default=None, help="a label of the tree measured (a commit), kept in meta"
    )
    ap.add_argument(
        "--baseline-tree", default=None, help="a label of the baseline tree, kept in meta"
    )
    ap.add_argument("--out", default=OUT)
    ap.add_argument(
        "--combine",
        nargs="+",
        default=None,
        help="runs' files (--out of separate runs): write them with --out's rows of other graphs",
    )
    ap.add_argument(
        "--merge",
        action="store_true",
        help="keep the rows of the kinds not measured in this run from the existing --out file",
    )
    a = ap.parse_args(argv)
    if a.case:
        print(json.dumps(run_case(json.loads(a.case))))
        return 0
    if a.combine:
        from jaxcons._io import atomic_write_bytes

        doc = combine(a.combine, a.out)
        atomic_write_bytes(a.out, (json.dumps(doc, indent=1) + "\n").encode())
        for r in doc["cases"]:
            print(_row(r))
        print(f"wrote {a.out}")
        return 0
    if a.quick:
        kw = dict(markov=(6, 8, 10), iid_cycle=(100, 200), iid_er=((300, 0.03),))
    else:
        kw = {}
    if a.markov is not None:
        kw["markov"] = a.markov
    if a.iid_cycle is not None:
        kw["iid_cycle"] = a.iid_cycle
    if a.no_er:
        kw["iid_er"] = ()
    elif a.er:
        kw["iid_er"] = tuple(
            (int(x.split(":")[0]), float(x.split(":")[1])) for x in a.er.split(",") if x
        )
    from jaxcons._io import atomic_write_bytes

    os.makedirs(os.path.dirname(a.out), exist_ok=True)

    markov = kw.get("markov", (8, 10, 12, 14, 16))
    kinds = {"markov"} if markov else set()
    if kw.get("iid_cycle", (1,)) or kw.get("iid_er", (1,)):
        kinds.add("iid")
    rows, kept = kept_rows(a.out, kinds) if a.merge else ([], {})

    def write(doc):
        if a.merge:  # the other kinds' rows as they were when this run started
            doc = {"cases": rows + doc["cases"], "meta": dict(doc["meta"], kept=kept)}
        atomic_write_bytes(a.out, (json.dumps(doc, indent=1) + "\n").encode())

    write(
        run(
            old_markov_max=a.old_markov_max,
            timeout=a.timeout,
            on_case=write,
            baseline_src=a.baseline_src,
            q=a.q,
            labels={
                k: v
                for k, v in (("tree", a.tree), ("baseline_tree", a.baseline_tree))
                if v is not None
            },
            **kw,
        )
    )
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
