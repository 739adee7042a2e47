"""Calibration of the tail diagnostic `k_hat` where the truth is known.

For each case (plain Monte Carlo of E||d(k)||^2, k = 1..K, with few paths per run, which is where
the plain error bar fails), `--seeds` independent runs; every (seed, step) interval
`mean_d2 +- 3 se_d2` either **misses** the exact E||d(k)||^2 (the second-moment recursion) or
**covers** it. The diagnostic **flags** a step when `k_hat > khat_limit(paths)`. Reported per
case: how many intervals miss, the fraction of the misses it flags (target >= 0.90) and the
fraction of the covering ones on which it stays quiet (target >= 0.90), and the same for the
trust status (`trust_d2`, which adds the exact comparison where it exists and is therefore
not what is calibrated here).

Beside them, **the best step-level rule** (`oracle_*`): an oracle that knows every step's miss
rate over the seeds flags the worst steps until it holds 90% of the misses. No diagnostic that
gives every run of a step the same verdict can be quieter on the covering intervals than it.
Where it is far below 0.90, the misses and the covers of one step differ only in whether a run
happened to sample the rare large paths (the covering runs are those that did, with a large
se): telling them apart needs information the run does not have.

Cases: paper4 (N = 4, x0 = [5, 2, 1, 1]) i.i.d. q = 0.5 at tau = 0.6, 1.0, 1.14 and Markov
p = 0.6, q = 0.9 at tau = 0.9, 1.1; cycle:32 i.i.d. q = 0.6 at tau = 0.9, 1.2 (x0 = N(0, 1)
entries, seed 0). Markov cycle:32 has no exact value (2^32 modes), so it cannot be calibrated
here.

Writes `benchmarks/results/tail_calibration.json` (atomically) and prints a table (also
`--markdown`, the guide's table). Run: `.venv/bin/python benchmarks/tail_calibration.py
[--seeds 200] [--paths 400] [--steps 30]` (a few minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

import jaxcons as jc
from jaxcons import _tail
from jaxcons._io import atomic_write_bytes

X0 = [5.0, 2.0, 1.0, 1.0]


def cases():
    g = jc.paper4()
    out = []
    for tau in (0.6, 1.0, 1.14):
        out.append((f"paper4 iid q=0.5 tau={tau}", jc.IIDModel(g, 0.5), tau, X0))
    for tau in (0.9, 1.1):
        out.append(
            (f"paper4 markov p=0.6 q=0.9 tau={tau}", jc.MarkovModel(g, p=0.6, q=0.9), tau, X0)
        )
    x32 = np.random.default_rng(0).normal(size=32).tolist()
    for tau in (0.9, 1.2):
        out.append((f"cycle:32 iid q=0.6 tau={tau}", jc.IIDModel(jc.cycle(32), 0.6), tau, x32))
    return out


def calibrate(name, model, tau, x0, seeds, paths, steps):
    limit = _tail.khat_limit(paths)
    miss = flag = tmiss = 0
    cover = quiet = tquiet = 0
    missed_all = []
    t0 = time.perf_counter()
    for seed in range(seeds):
        r = jc.simulate(
            model, tau, x0, paths=paths, steps=steps, seed=seed, estimator="plain",
            exact="on", progress=False,
        )  # fmt: skip
        ks = slice(1, None)
        err = np.abs(r.mean_d2[ks] - r.exact_d2[ks])
        missed = ~(err <= 3.0 * r.se_d2[ks])
        missed_all.append(missed)
        flagged = ~(r.k_hat[ks] <= limit)  # NaN (no fit) counts as flagged
        untrusted = r.trust_d2[ks] == "unreliable"
        miss += int(missed.sum())
        flag += int((missed & flagged).sum())
        tmiss += int((missed & untrusted).sum())
        cover += int((~missed).sum())
        quiet += int((~missed & ~flagged).sum())
        tquiet += int((~missed & ~untrusted).sum())
    return {
        "case": name,
        "paths": paths,
        "steps": steps,
        "seeds": seeds,
        "khat_limit": limit,
        "intervals": miss + cover,
        "miss": miss,
        "flagged_of_miss": flag / miss if miss else None,
        "quiet_of_cover": quiet / cover if cover else None,
        "trust_unreliable_of_miss": tmiss / miss if miss else None,
        "trust_quiet_of_cover": tquiet / cover if cover else None,
        **_step_oracle(np.array(missed_all)),
        "wall_s": time.perf_counter() - t0,
    }


def _step_oracle(missed: np.ndarray, target: float = 0.9) -> dict:
    """The best any diagnostic that flags whole steps could do: an oracle that knows each
    step's miss rate over the seeds (`missed`, shape `(seeds, steps)`) and flags the steps with
    the highest rates until it flags `target` of the misses; its quiet fraction on the covering
    intervals bounds that of every rule that treats all runs of a step alike."""
    total = int(missed.sum())
    if total == 0:
        return {"oracle_steps": 0, "oracle_flagged_of_miss": None, "oracle_quiet_of_cover": None}
    rate = missed.mean(axis=0)
    flagged = np.zeros(missed.shape[1], bool)
    for j in np.argsort(-rate, kind="stable"):
        if missed[:, flagged].sum() >= target * total:
            break
        flagged[j] = True
    cover = ~missed
    return {
        "oracle_steps": int(flagged.sum()),
        "oracle_flagged_of_miss": float(missed[:, flagged].sum() / total),
        "oracle_quiet_of_cover": float(cover[:, ~flagged].sum() / cover.sum()),
    }


def _fmt(v):
    return "-" if v is None else f"{v:.3f}"


def markdown(res) -> str:
    lines = [
        "| case | paths | intervals | missing (> 3 se) | k_hat flags, of the missing | "
        "k_hat quiet, of the covering | best step-level rule: quiet, of the covering |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in res["cases"]:
        lines.append(
            f"| {r['case']} | {r['paths']} | {r['intervals']} | {r['miss']} | "
            f"{_fmt(r['flagged_of_miss'])} | {_fmt(r['quiet_of_cover'])} | "
            f"{_fmt(r.get('oracle_quiet_of_cover'))} |"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--paths", type=int, default=400)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--only", default=None, help="run only cases whose name contains this")
    ap.add_argument(
        "--out", default=os.path.join(os.path.dirname(__file__), "results", "tail_calibration.json")
    )
    ap.add_argument(
        "--markdown", metavar="JSON", help="print the guide's table from a results file"
    )
    args = ap.parse_args(argv)
    if args.markdown:
        with open(args.markdown) as f:
            print(markdown(json.load(f)))
        return 0
    res = {
        "description": "tail diagnostic calibration: plain Monte Carlo, intervals mean +- 3 se "
        "of E||d(k)||^2 against the exact value; flag = k_hat > khat_limit(paths)",
        "version": jc.__version__,
        "cases": [],
    }
    for name, model, tau, x0 in cases():
        if args.only and args.only not in name:
            continue
        r = calibrate(name, model, tau, x0, args.seeds, args.paths, args.steps)
        res["cases"].append(r)
        print(
            f"{name:34s} miss {r['miss']:5d}/{r['intervals']:5d}  "
            f"flagged {_fmt(r['flagged_of_miss'])}  quiet {_fmt(r['quiet_of_cover'])}  "
            f"(trust: {_fmt(r['trust_unreliable_of_miss'])}, "
            f"{_fmt(r['trust_quiet_of_cover'])})  {r['wall_s']:.0f} s",
            flush=True,
        )
    atomic_write_bytes(args.out, (json.dumps(res, indent=2) + "\n").encode())
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
