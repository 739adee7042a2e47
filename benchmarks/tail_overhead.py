"""What the tail diagnostic costs plain Monte Carlo: the same runs with and without it, interleaved.

`jaxcons.simulate` always streams the tail entries of `k_hat` (`jaxcons._tail`); here the plan is
switched off (`_simulate.with_tail` replaced by the identity) for the "without" runs, in the
same process, alternating with the "with" runs round by round, so that a change in the machine's
load hits both alike. Cases: (a) paper4, i.i.d. q = 0.5, tau = 1, x0 = [5, 2, 1, 1], and (b)
cycle:32, i.i.d. q = 0.6, tau = 1, each with the native kernel and the XLA program (xoshiro128++,
the default generator there). The rate is that of the whole call, `P K / t(P)` after compilation
(the host's merge of the tail entries costs about the same for every run size, so the difference
of two run sizes that `benchmarks/mc_throughput.py` takes would hide it). Reported: per round the
ratio with / without, and its median.

Writes `benchmarks/results/tail_overhead.json` (atomically) and prints a table. Run:
`.venv/bin/python benchmarks/tail_overhead.py [--rounds 5] [--threads 2]`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--rounds", type=int, default=5)
ap.add_argument("--threads", type=int, default=2, help="host devices")
ap.add_argument(
    "--out", default=os.path.join(os.path.dirname(__file__), "results", "tail_overhead.json")
)
ARGS = ap.parse_args()

import jax  # noqa: E402

jax.config.update("jax_num_cpu_devices", ARGS.threads)

import numpy as np  # noqa: E402

import jaxcons as jc  # noqa: E402
from jaxcons import _simulate  # noqa: E402
from jaxcons._io import atomic_write_bytes  # noqa: E402

REAL_WITH_TAIL = _simulate.with_tail


def _identity(est, paths):
    return est


CASES = {
    "a": (jc.IIDModel(jc.paper4(), 0.5), [5.0, 2.0, 1.0, 1.0], 400_000, 50),
    "b": (jc.IIDModel(jc.cycle(32), 0.6), list(range(32)), 40_000, 200),
}


def timed(model, x0, paths, steps, kernel, tail):
    _simulate.with_tail = REAL_WITH_TAIL if tail else _identity
    try:
        t0 = time.perf_counter()
        r = jc.simulate(
            model, 1.0, x0, paths=paths, steps=steps, seed=1, estimator="plain", kernel=kernel,
            exact="off", progress=False,
        )  # fmt: skip
        return time.perf_counter() - t0, r
    finally:
        _simulate.with_tail = REAL_WITH_TAIL


def rate(model, x0, paths, steps, kernel, tail):
    t, r = timed(model, x0, paths, steps, kernel, tail)
    return paths * steps / t, r


def main():
    out = {"rounds": ARGS.rounds, "threads": ARGS.threads, "version": jc.__version__, "cases": {}}
    for name, (model, x0, paths, steps) in CASES.items():
        for kernel in ("native", "xla"):
            for tail in (True, False):  # compile both first
                timed(model, x0, paths, steps, kernel, tail)
            with_, without, ratios = [], [], []
            for rnd in range(ARGS.rounds):
                order = (True, False) if rnd % 2 == 0 else (False, True)
                got = {}
                for tail in order:
                    got[tail], r = rate(model, x0, paths, steps, kernel, tail)
                    if tail:
                        assert r.k_hat is not None
                with_.append(got[True])
                without.append(got[False])
                ratios.append(got[True] / got[False])
            key = f"{name}[{kernel}]"
            out["cases"][key] = {
                "paths": paths,
                "steps": steps,
                "kernel": r.metadata["kernel"],
                "with_tail_path_steps_per_s": with_,
                "without_tail_path_steps_per_s": without,
                "ratio_with_over_without": ratios,
                "median_ratio": float(np.median(ratios)),
            }
            print(
                f"{key:12s} with {np.median(with_):.3g}  without {np.median(without):.3g}  "
                f"ratio median {np.median(ratios):.3f}  rounds {np.round(ratios, 3).tolist()}",
                flush=True,
            )
    out["load_average"] = os.getloadavg()
    atomic_write_bytes(ARGS.out, (json.dumps(out, indent=2) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
