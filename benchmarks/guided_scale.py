"""Guided estimator at scale: time to 1% relative standard error of E[X^2(K)] on Erdos-Renyi
graphs, the default sampler against the baselines in the same run.

For each graph (i.i.d. links, q = 0.8, x0 = (0, 1, ..., N-1), tau near tau_dagger so that the
moments neither grow nor decay geometrically, K = 100 steps) and each sampler:

- `tables_s`: building the exact tables (forward moments and the adjoint `H_k`);
- a pilot run (tables, compilation and the run of `paths`) and the main run, the same call
  again (the same compiled program): the run time per path, the compilation time (pilot minus
  main), the path-steps/s and the relative standard error of E[X^2(K)] at `paths` follow;
- `paths_to_1pct = paths (rel_se / 0.01)^2` and `seconds_to_1pct = tables_s + compile_s +
  paths_to_1pct / paths_per_s` (likewise for 0.2%);
- `max_abs_z`: the largest |z| of the estimated E||d(k)||^2 against the exact value over
  k = 1..K (the main run), and whether every step is within 4 standard errors.

Rows per graph, interleaved in the same run, each in a fresh interpreter (its own compilation):
the default sampler of this tree (`"nodes"`: `proposals.iid_nodes_step`) and, with
`--baseline-src DIR`, the default sampler of an earlier source tree (`DIR/src`: the baseline;
`commit` records each row's tree), both with the default generator (`rng="auto"`).
`--rounds R` repeats the interleaved rows R times. `--user-call`: each row also times a
user's call for 1% (`user_call_1pct`: `simulate` with the defaults and the paths the row
estimates, in a fresh interpreter: tables, compilation and the run, imports apart).
`--cli-call REL_SE`: each row of this tree also runs the command line for that relative
standard error (`cli_call`: `jaxcons simulate --estimator guided` in a fresh process, imports
included; the command line gives JAX one host device per core) with the paths the row
estimates times `CLI_MARGIN`, and records the standard error it reached. Every
time is also given in process CPU seconds (`*_cpu_s`, `cpu_seconds_to_*`: all threads; on a
shared machine the wall times follow the load) with the load average.

    .venv/bin/python benchmarks/guided_scale.py [--graphs er:80:0.06:1,...] [--quick]
        [--baseline-src DIR] [--rounds R] [--paths N] [--user-call] [--cli-call 0.002]

JSON: `benchmarks/results/guided_scale.json` (written atomically; rows of graphs not rerun are
kept from the file); `run(...)` returns the same dict (for `benchmarks/scale.py`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time

import numpy as np

#: graph spec -> (tau, pilot paths, main paths) per sampler
CASES = {
    "er:80:0.06:1": {"tau": 0.24, "edges": (1024, 4096), "grouped": (1024, 4096)},
    "er:300:0.03:1": {"tau": 0.145, "edges": (256, 1024), "grouped": (512, 2048)},
    "er:1000:0.01:1": {"tau": 0.128, "edges": (128, 256), "grouped": (256, 1024)},
}
for _c in CASES.values():  # the by-destination samplers run the same sizes
    _c["nodes"] = _c["default"] = _c["grouped"]
HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "guided_scale.json")


def _write_atomic(path: str, obj) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(obj, fh, indent=1, sort_keys=True)
            fh.write("\n")
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _one(spec: str, sampler: str, tau: float, steps: int, pilot: int, paths: int,
         rng: str | None = None) -> dict:  # fmt: skip
    import jax

    import jaxcons as jc
    from jaxcons._estimators import guided as G
    from jaxcons._estimators.tables import guided_tables

    try:
        from jaxcons._estimators import guided_dispatch as D
    except ImportError:  # a baseline tree from before the split: the choice lived in guided
        D = G

    g = jc.from_spec(spec)
    model = jc.IIDModel(g, 0.8)
    x0 = np.arange(g.n, dtype=np.float64)
    old = D.default_sampler
    if sampler != "default":  # the sampler under test (else the tree's own choice)
        D.default_sampler = lambda *a, **k: sampler
    try:
        t, c = time.perf_counter(), time.process_time()
        tab = guided_tables(model, tau, steps, x0=x0)
        t_tab, c_tab = time.perf_counter() - t, time.process_time() - c
        kw = dict(steps=steps, seed=1, estimator="guided", progress=False,
                  devices=jax.devices()[:1], rng=rng or "auto")  # fmt: skip
        # the pilot is the main run itself (`paths`): the compiled program depends on the
        # run's size (with a one-tile pilot, even in chunks of the pilot's size, the main run
        # took about a first call's CPU time: it compiled again inside its timed run)
        pilot = paths
        t, c = time.perf_counter(), time.process_time()
        jc.simulate(model, tau, x0, paths=pilot, **kw)
        t_a, c_a = time.perf_counter() - t, time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
        r = jc.simulate(model, tau, x0, paths=paths, **kw)
        t_b, c_b = time.perf_counter() - t, time.process_time() - c
    finally:
        D.default_sampler = old
    per_path = max(t_b - t_tab, 1e-9) / paths
    compile_s = max(t_a - t_b, 0.0)
    # the same in process CPU seconds (all threads): on a shared machine wall times follow the
    # load, CPU times much less (the tables' own CPU seconds, not their wall time, come off)
    cpu_path = max(c_b - c_tab, 1e-9) / paths
    compile_cpu = max(c_a - c_b, 0.0)
    rel = float(r.se_X2[-1] / r.mean_X2[-1])
    z = (r.mean_d2[1:] - tab.m[1:]) / r.se_d2[1:]
    out = {
        "graph": spec,
        "nodes": g.n,
        "edges": g.num_edges,
        "sampler": r.metadata.get("layout", "").split(" ")[0].replace("guided-", ""),
        "rng": r.metadata.get("rng"),
        "layout": r.metadata.get("layout"),
        "tile": r.metadata["tile"],
        "tau": tau,
        "steps": steps,
        "pilot_paths": pilot,
        "paths": paths,
        "tables_s": t_tab,
        "tables_cpu_s": c_tab,
        "pilot_wall_s": t_a,
        "main_wall_s": t_b,
        "compile_s": compile_s,
        "pilot_cpu_s": c_a,
        "main_cpu_s": c_b,
        "compile_cpu_s": compile_cpu,
        "load_average": list(os.getloadavg()),
        "path_steps_per_s": steps / per_path,
        "path_edge_steps_per_s": steps * g.num_edges / per_path,
        "rel_se_X2_K": rel,
        "max_abs_z_d2": float(np.nanmax(np.abs(z))),
        "all_within_4se": bool(np.all(np.abs(z) < 4.0)),
    }
    for name, target in (("1pct", 0.01), ("0p2pct", 0.002)):
        need = paths * (rel / target) ** 2
        out[f"paths_to_{name}"] = need
        out[f"seconds_to_{name}"] = t_tab + compile_s + per_path * need
        out[f"cpu_seconds_to_{name}"] = c_tab + compile_cpu + cpu_path * need
    return out


def _user_call(spec: str, tau: float, steps: int, paths: int) -> dict:
    """A user's call in this (fresh) interpreter: `simulate(..., estimator="guided",
    paths=paths)` with every other argument at its default, its wall and process CPU seconds
    (tables, compilation and the run; the imports before it are timed apart)."""
    t = time.perf_counter()
    import jaxcons as jc

    t_imp = time.perf_counter() - t
    g = jc.from_spec(spec)
    model = jc.IIDModel(g, 0.8)
    x0 = np.arange(g.n, dtype=np.float64)
    t, c = time.perf_counter(), time.process_time()
    r = jc.simulate(model, tau, x0, estimator="guided", paths=paths, steps=steps, progress=False)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    return {"paths": paths, "wall_s": wall, "cpu_s": cpu, "import_s": t_imp,
            "rel_se_X2_K": float(r.se_X2[-1] / r.mean_X2[-1]),
            "load_average": list(os.getloadavg())}  # fmt: skip


#: `--cli-call`: the paths of the command-line run are the row's estimate for the target times
#: this margin (the standard error of a run varies from seed to seed around the estimate)
CLI_MARGIN = 1.15


def _cli_call(src: str, spec: str, tau: float, steps: int, paths: int) -> dict:
    """The command line as a user runs it, `jaxcons simulate --estimator guided` in a fresh
    process (which gives JAX one host device per core), with `x0 = 0..N-1` from a file: the
    process's wall and CPU seconds, imports included, and what its JSON reports."""
    import resource
    import subprocess

    n = int(spec.split(":")[1])
    with tempfile.TemporaryDirectory() as tmp:
        x0, js = os.path.join(tmp, "x0.npy"), os.path.join(tmp, "out.json")
        np.save(x0, np.arange(n, dtype=np.float64))
        argv = ["simulate", "--graph", spec, "--q", "0.8", "--tau", repr(tau), "--x0", x0,
                "--estimator", "guided", "--paths", str(paths), "--steps", str(steps),
                "--json", js, "--quiet"]  # fmt: skip
        code = "import sys; from jaxcons._cli import main; sys.exit(main(sys.argv[1:]))"
        env = dict(os.environ, PYTHONPATH=os.path.join(src, "src"))
        env.pop("XLA_FLAGS", None)
        env.pop("JAX_NUM_CPU_DEVICES", None)
        load = os.getloadavg()[0]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", code, *argv], env=env, check=True,
                       capture_output=True, text=True)  # fmt: skip
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        with open(js) as fh:
            d = json.load(fh)
    last = d["data"][-1]
    trust = [r["trust_X2"] for r in d["data"]]
    shown = ["X0.npy" if a == x0 else a for a in argv if a != js]  # no temporary paths
    shown.remove("--json")
    return {"paths": paths, "argv": ["jaxcons", *shown],
            "wall_s": wall,
            "cpu_s": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
            "devices": d["metadata"].get("devices"),
            "rel_se_X2_K": float(last["se_X2"] / last["mean_X2"]),
            "trust_X2_counts": {k: trust.count(k) for k in sorted(set(trust))},
            "load_before": load, "load_after": os.getloadavg()[0]}  # fmt: skip


def _commit(src: str) -> str:
    """The git commit of the source tree `src` (with "+changes" where its files differ)."""
    import subprocess

    def git(*a):
        return subprocess.run(["git", "-C", src, *a], capture_output=True, text=True).stdout

    head = git("rev-parse", "--short", "HEAD").strip() or "unknown"
    return head + ("+changes" if git("status", "--porcelain", "--untracked-files=no").strip()
                   else "")  # fmt: skip


def _one_in_subprocess(src: str, spec: str, sampler: str, tau: float, steps: int, pilot: int,
                       paths: int, call: str = "_one") -> dict:  # fmt: skip
    """`_one` (or `_user_call`: `call`) in a fresh interpreter importing jaxcons from `src`
    (its own compilation)."""
    import subprocess

    args = (spec, tau, steps, paths) if call == "_user_call" else (spec, sampler, tau, steps,
                                                                   pilot, paths)  # fmt: skip
    code = (
        "import json, sys\n"
        f"sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r})\n"
        "import guided_scale as B\n"
        f"print(json.dumps(B.{call}(*{args!r})))\n"
    )
    env = dict(os.environ, PYTHONPATH=os.path.join(src, "src"))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def run(graphs=None, *, steps: int = 100, baseline_max_nodes: int = 300, quick: bool = False,
        out: str | None = OUT, baseline_src: str | None = None, rounds: int = 1,
        paths: int | None = None, user_call: bool = False,
        cli_call: float | None = None) -> dict:  # fmt: skip
    """Measure every graph of `graphs` (default: `CASES`): this tree's default and grouped
    samplers and, with `baseline_src`, that tree's default, interleaved over `rounds`; returns
    the results dict (and writes it to `out` atomically unless `out` is None)."""
    import jax

    graphs = list(CASES) if graphs is None else list(graphs)
    rows = []
    trees = [("this", HERE, "default")]
    if baseline_src:
        trees.insert(0, ("baseline", baseline_src, "default"))
    for rnd in range(rounds):
        for spec in graphs:
            case = CASES[spec]
            for tree, src, sampler in trees:
                if tree == "baseline" and int(spec.split(":")[1]) > baseline_max_nodes:
                    continue  # the baseline's rows of the largest graphs take too long
                pilot, main = case[sampler]
                main = paths or main
                if quick:
                    pilot, main = max(64, pilot // 4), max(128, main // 4)
                row = _one_in_subprocess(src, spec, sampler, case["tau"], steps, pilot, main)
                row.update(tree=tree, commit=_commit(src), round=rnd)
                if user_call:  # a user's call for 1%, at the paths this row estimates
                    need = int(math.ceil(row["paths_to_1pct"]))
                    row["user_call_1pct"] = _one_in_subprocess(
                        src, spec, sampler, case["tau"], steps, 0, need, call="_user_call"
                    )
                if cli_call and tree == "this":  # the command line to `cli_call` rel. se
                    est = row["paths"] * (row["rel_se_X2_K"] / cli_call) ** 2
                    row["cli_call"] = dict(
                        _cli_call(src, spec, case["tau"], steps, int(math.ceil(CLI_MARGIN * est))),
                        target_rel_se=cli_call,
                    )
                rows.append(row)
                print(
                    f"{spec:14s} {tree:8s} {row['sampler']:7s} {row['rng']:12s} tables "
                    f"{row['tables_s']:5.1f}s compile {row['compile_s']:6.1f}s "
                    f"{row['path_steps_per_s']:9.3g} path-steps/s  rel se {row['rel_se_X2_K']:.4f}"
                    f" at {main}  1%: {row['paths_to_1pct']:7.0f} paths "
                    f"{row['seconds_to_1pct']:7.1f}s"
                    f"  0.2%: {row['seconds_to_0p2pct']:7.1f}s  (CPU s: 1% "
                    f"{row['cpu_seconds_to_1pct']:.1f}, 0.2% {row['cpu_seconds_to_0p2pct']:.1f}, "
                    f"compile {row['compile_cpu_s']:.1f})  max|z| {row['max_abs_z_d2']:.2f}  load "
                    f"{row['load_average'][0]:.1f}",
                    flush=True,
                )
                if "cli_call" in row:
                    u = row["cli_call"]
                    print(f"{'':14s} {tree:8s} command line, {u['paths']} paths on "
                          f"{u['devices']} devices: {u['wall_s']:.1f} s wall (imports included), "
                          f"{u['cpu_s']:.1f} CPU s, rel se {u['rel_se_X2_K']:.4f} (target "
                          f"{cli_call}), trust {u['trust_X2_counts']}, load "
                          f"{u['load_before']:.1f}", flush=True)  # fmt: skip
                if user_call:
                    u = row["user_call_1pct"]
                    print(f"{'':14s} {tree:8s} user's call, {u['paths']} paths: {u['wall_s']:.1f} s"
                          f" wall, {u['cpu_s']:.1f} CPU s, rel se {u['rel_se_X2_K']:.4f}, load "
                          f"{u['load_average'][0]:.1f}", flush=True)  # fmt: skip
    res = {
        "benchmark": "guided_scale",
        "model": "iid q=0.8, x0 = 0..N-1, tau near tau_dagger",
        "steps": steps,
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "jax": jax.__version__,
            "device": jax.devices()[0].platform,
        },  # fmt: skip
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "rows": rows,
    }
    if out is not None:
        if os.path.exists(out):  # keep the Markov section and the graphs not rerun
            with open(out) as fh:
                old = json.load(fh)
            if "markov" in old:
                res["markov"] = old["markov"]
            kept = [r for r in old.get("rows", []) if r.get("graph") not in graphs]
            for r in kept:
                r.setdefault("from_earlier_run", old.get("time_utc", "unknown"))
            res["rows"] = rows + kept
        _write_atomic(out, res)
    return res


#: The Markov cases: directed cycles, p = 0.3, q = 0.8, tau = 1.2, x0 = (0, ..., N-1),
#: stationary edge start, 60 steps; the surrogate-guided estimator (`estimator="auto"` picks it
#: where the exact mode tables are infeasible).
MARKOV = {"n": (16, 24), "p": 0.3, "q": 0.8, "tau": 1.2, "steps": 60, "paths": 20000}
EXACT_CACHE = os.path.join(os.path.dirname(OUT), "guided_markov_exact.json")


def _markov_exact(n: int, steps: int, recompute: bool) -> list | None:
    """The exact Markov E||d(k)||^2 of cycle:n (the mode recursion, minutes for n = 16),
    cached in `EXACT_CACHE` (recomputed with `recompute`); `None` past 16 edges."""
    import jaxcons as jc

    if n > 16:
        return None
    key = f"cycle:{n}:p{MARKOV['p']}:q{MARKOV['q']}:tau{MARKOV['tau']}:K{steps}"
    cache = {}
    if os.path.exists(EXACT_CACHE):
        with open(EXACT_CACHE) as fh:
            cache = json.load(fh)
    if recompute or key not in cache:
        m = jc.MarkovModel(jc.cycle(n), p=MARKOV["p"], q=MARKOV["q"])
        t = time.perf_counter()
        d2 = jc.exact_second_moments(m, MARKOV["tau"], np.arange(n, dtype=float), steps).d2
        cache[key] = {"d2": np.asarray(d2).tolist(), "seconds": time.perf_counter() - t}
        _write_atomic(EXACT_CACHE, cache)
    return cache[key]["d2"]


def run_markov(ns=None, *, paths: int | None = None, recompute_exact: bool = False) -> list:
    """The surrogate-guided Markov runs of `MARKOV`: wall time, relative se at the last step,
    and (cycle:16) the largest |z| against the exact moments."""
    import jax

    import jaxcons as jc

    rows = []
    K = MARKOV["steps"]
    for n in ns or MARKOV["n"]:
        m = jc.MarkovModel(jc.cycle(n), p=MARKOV["p"], q=MARKOV["q"])
        S = paths or MARKOV["paths"]
        t = time.perf_counter()
        r = jc.simulate(m, MARKOV["tau"], np.arange(n, dtype=float), paths=S, steps=K, seed=1,
                        estimator="auto", progress=False, devices=jax.devices()[:1])  # fmt: skip
        wall = time.perf_counter() - t
        row = {
            "graph": f"cycle:{n}",
            "paths": S,
            "steps": K,
            "layout": r.metadata.get("layout"),
            "wall_s": wall,
            "rel_se_d2_K": float(r.se_d2[-1] / r.mean_d2[-1]),
            "rel_se_X2_K": float(r.se_X2[-1] / r.mean_X2[-1]),
            "paths_to_1pct_d2": S * float(r.se_d2[-1] / r.mean_d2[-1] / 0.01) ** 2,
            "ess_K": float(r.ess[-1]),
        }
        trust = getattr(r, "trust_d2", None)
        if trust is not None:
            row["trust_d2"] = sorted({str(v) for v in np.asarray(trust).tolist()})
        ex = _markov_exact(n, K, recompute_exact)
        if ex is not None:
            z = (r.mean_d2[1:] - np.asarray(ex)[1:]) / r.se_d2[1:]
            row["max_abs_z_d2"] = float(np.nanmax(np.abs(z)))
            row["all_within_4se"] = bool(np.all(np.abs(z) < 4.0))
        rows.append(row)
        print(f"markov cycle:{n:<3d} {S} paths {wall:6.1f}s  rel se d2(K) {row['rel_se_d2_K']:.4f}"
              f"  max|z| {row.get('max_abs_z_d2', float('nan')):.2f}", flush=True)  # fmt: skip
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--graphs", default=",".join(CASES), help="comma-separated specs of CASES")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--baseline-max-nodes", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="a quarter of the paths")
    ap.add_argument("--out", default=OUT)
    ap.add_argument("--markov", action="store_true", help="the Markov cycle cases instead")
    ap.add_argument("--recompute-exact", action="store_true")
    ap.add_argument(
        "--baseline-src",
        default=None,
        help="an earlier source tree (its src/ is imported) run as the baseline",
    )
    ap.add_argument("--rounds", type=int, default=1, help="interleaved repetitions")
    ap.add_argument("--paths", type=int, default=None, help="main-run paths (all rows)")
    ap.add_argument(
        "--user-call",
        action="store_true",
        help="also time a user's call for 1%% in a fresh interpreter (per row)",
    )
    ap.add_argument(
        "--cli-call",
        type=float,
        default=None,
        metavar="REL_SE",
        help="also time the command line (fresh process, imports included, one device per "
        "core) for this relative standard error, e.g. 0.002 (per row of this tree)",
    )
    a = ap.parse_args(argv)
    if a.cli_call is not None and not 0 < a.cli_call < 1:
        ap.error(f"--cli-call must be a relative standard error in (0, 1), got {a.cli_call}")
    if a.markov:
        rows = run_markov(recompute_exact=a.recompute_exact)
        res = {}
        if os.path.exists(a.out):
            with open(a.out) as fh:
                res = json.load(fh)
        res["markov"] = {"case": {k: v for k, v in MARKOV.items() if k != "n"}, "rows": rows}
        _write_atomic(a.out, res)
        return 0
    graphs = [s for s in a.graphs.split(",") if s]
    bad = [s for s in graphs if s not in CASES]
    if bad:
        ap.error(f"unknown graph(s) {bad}; choose from {list(CASES)}")
    run(graphs, steps=a.steps, baseline_max_nodes=a.baseline_max_nodes, quick=a.quick,
        out=a.out, baseline_src=a.baseline_src, rounds=a.rounds, paths=a.paths,
        user_call=a.user_call, cli_call=a.cli_call)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
