"""Scale-out benchmark: path-steps per second with 1 and 2 host devices and 1 and 2 processes.

Case (a) of the throughput benchmark (paper4, i.i.d. q = 0.5, tau = 1, x0 = [5, 2, 1, 1],
50 steps), run in fresh subprocesses so that each configuration gets its own device count:

- 1 process x 1 host device (the baseline),
- 1 process x 2 host devices (shard_map over both cores),
- 2 processes x 1 host device each (jax.distributed on 127.0.0.1, gloo collectives), each
  process pinned to its own core (as a cluster launcher would bind them).

Each worker runs the estimate once to compile (timed apart), then times the same estimate again.
All configurations must give bitwise the same statistics; the script checks that before it
reports any speed. Writes benchmarks/results/scaling.json.

    python benchmarks/scaling.py [--paths 1000000] [--steps 50] [--repeats 3]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import socket
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _pin(process_id: int, num_processes: int) -> list[int] | None:
    """Give each process its own share of the cores (as `srun --cpu-bind` or `taskset` would).

    Unpinned, the processes' runtime threads migrate between the two cores and each process
    runs about half as fast as it does pinned (measured here: 2 processes 0.89x vs 1.75x).
    """
    cpus = sorted(os.sched_getaffinity(0))
    if num_processes < 2 or len(cpus) < num_processes:
        return None
    k = len(cpus) // num_processes
    mine = cpus[process_id * k : (process_id + 1) * k]
    os.sched_setaffinity(0, mine)
    return mine


def worker(args) -> None:
    pinned = _pin(args.process_id, args.num_processes)
    if args.num_processes > 1:
        from jaxcons._distributed import DistributedConfig, initialize_distributed

        initialize_distributed(
            DistributedConfig(args.coordinator, args.num_processes, args.process_id, timeout_s=120)
        )
    import jax
    import numpy as np

    import jaxcons as jc

    model = jc.IIDModel(jc.paper4(), 0.5)
    kw = dict(paths=args.paths, steps=args.steps, seed=0, progress=False)
    t0 = time.perf_counter()
    first = jc.simulate(model, 1.0, [5, 2, 1, 1], **kw)
    t_first = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        r = jc.simulate(model, 1.0, [5, 2, 1, 1], **kw)
        times.append(time.perf_counter() - t0)
    digest = hashlib.sha256(
        np.concatenate([r.mean_X2, r.se_X2, r.mean_d2, r.se_d2]).tobytes()
    ).hexdigest()[:16]
    assert np.array_equal(first.mean_X2, r.mean_X2)
    out = {
        "process_id": jax.process_index(),
        "processes": jax.process_count(),
        "devices": len(jax.devices()),
        "best_s": min(times),
        "median_s": sorted(times)[len(times) // 2],
        "first_call_s": t_first,
        "digest": digest,
        "pinned_cpus": pinned,
    }
    print("RESULT " + json.dumps(out), flush=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(nproc: int, devices: int, args) -> dict:
    env = dict(os.environ, JAX_NUM_CPU_DEVICES=str(devices), JAX_PLATFORMS="cpu")
    base = [
        sys.executable,
        os.path.abspath(__file__),
        "--worker",
        "--paths",
        str(args.paths),
        "--steps",
        str(args.steps),
        "--repeats",
        str(args.repeats),
    ]
    port = _free_port()
    procs = []
    for pid in range(nproc):
        cmd = base + [
            "--num-processes",
            str(nproc),
            "--process-id",
            str(pid),
            "--coordinator",
            f"127.0.0.1:{port}",
        ]
        procs.append(
            subprocess.Popen(
                cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        )
    results = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=1200)
            if p.returncode != 0:
                raise RuntimeError(f"worker failed ({p.returncode}):\n{err[-3000:]}")
            line = [ln for ln in out.splitlines() if ln.startswith("RESULT ")][-1]
            results.append(json.loads(line[len("RESULT ") :]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    digests = {r["digest"] for r in results}
    assert len(digests) == 1, f"processes disagree: {results}"
    # A multi-process run is as slow as its slowest process.
    best = max(r["best_s"] for r in results)
    median = max(r["median_s"] for r in results)
    return {
        "processes": nproc,
        "devices_per_process": devices,
        "devices": results[0]["devices"],
        "best_s": best,
        "median_s": median,
        "first_call_s": max(r["first_call_s"] for r in results),
        "path_steps_per_s": args.paths * args.steps / best,
        "digest": results[0]["digest"],
        "pinned_cpus": [r["pinned_cpus"] for r in results],
    }


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--paths", type=int, default=1_000_000)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--num-processes", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--process-id", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--coordinator", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "scaling.json"))
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return

    configs = [(1, 1), (1, 2), (2, 1)]
    rows = [_launch(nproc, dev, args) for nproc, dev in configs]
    assert len({r["digest"] for r in rows}) == 1, "configurations disagree bitwise"
    base = rows[0]["path_steps_per_s"]
    print(
        f"case (a): paper4 iid q=0.5 tau=1, {args.paths} paths x {args.steps} steps; "
        f"best of {args.repeats}, compile excluded"
    )
    print(
        f"{'configuration':<28s}{'devices':>8s}{'best s':>10s}"
        f"{'path-steps/s':>16s}{'speed-up':>10s}"
    )
    for r in rows:
        r["speedup_vs_1x1"] = r["path_steps_per_s"] / base
        name = f"{r['processes']} process(es) x {r['devices_per_process']} device(s)"
        print(
            f"{name:<28s}{r['devices']:>8d}{r['best_s']:>10.3f}{r['path_steps_per_s']:>16.3e}"
            f"{r['speedup_vs_1x1']:>10.2f}"
        )
    print("all configurations bitwise identical: digest", rows[0]["digest"])
    import platform

    doc = {
        "benchmark": "scaling",
        "case": "paper4 iid q=0.5 tau=1 x0=[5,2,1,1]",
        "paths": args.paths,
        "steps": args.steps,
        "repeats": args.repeats,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform()},
        "configurations": rows,
        "speedup_1_to_2_devices": rows[1]["speedup_vs_1x1"],
        "speedup_1_to_2_processes": rows[2]["speedup_vs_1x1"],
    }
    sys.path.insert(0, os.path.join(HERE, "..", "src"))
    from jaxcons._io import write_json

    write_json(args.out, doc)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
