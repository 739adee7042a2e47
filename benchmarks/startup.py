"""Start-up time of a fresh process: `import ml_dtypes`, `import jaxcons`, `jaxcons --help`.

Every process that uses jaxcons pays its imports once: the command line on each call, each
process of a distributed run, each test subprocess. Most of it is JAX's; JAX imports its dtype
library ml_dtypes, whose release 0.7.0 registers its NumPy loops in quadratic time (the reason
pyproject.toml excludes it). This benchmark times the three commands in fresh interpreters
with the installed ml_dtypes ("installed") beside another release ("alternative": a directory
holding it, put first on `sys.path`), rounds interleaved, medians reported.

    python -m pip install --no-deps --target /tmp/mld070 ml_dtypes==0.7.0
    python benchmarks/startup.py --alt-site /tmp/mld070 [--rounds 7]
    python benchmarks/startup.py --markdown benchmarks/results/startup.json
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
sys.path.insert(0, HERE)
from peers.common import processor, spread, write_results  # noqa: E402

#: (name, Python code run in a fresh interpreter)
COMMANDS = [
    ("import ml_dtypes", "import ml_dtypes"),
    ("import jaxcons", "import jaxcons"),
    (
        "jaxcons --help",
        "import sys; from jaxcons._cli import main; sys.argv = ['jaxcons', '--help']\n"
        "try:\n    main()\nexcept SystemExit:\n    pass",
    ),
]

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--alt-site", help="a directory holding another ml_dtypes release")
ap.add_argument("--rounds", type=int, default=7, help="interleaved rounds")
ap.add_argument("--out", default=os.path.join(HERE, "results", "startup.json"))
ap.add_argument("--markdown", metavar="JSON", help="print the README table from a results file")


def version(site: str | None) -> str:
    code = "import ml_dtypes; print(ml_dtypes.__version__)"
    return run(code, site, capture=True).strip()


def run(code: str, site: str | None, capture: bool = False):
    env = dict(os.environ)
    if site:
        env["PYTHONPATH"] = site + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )
    if out.returncode:
        raise RuntimeError(f"{code!r} failed: {out.stderr[-2000:]}")
    return out.stdout if capture else None


def measure(code: str, site: str | None) -> dict:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    run(code, site)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    return {"wall_s": wall, "cpu_s": cpu, "load": os.getloadavg()[0]}


def markdown(res) -> str:
    v = res["variants"]
    names = list(v)
    head = " | ".join(f"{n} (ml_dtypes {v[n]['ml_dtypes']}) s" for n in names)
    lines = [f"| command | {head} |", "|---" * (len(names) + 1) + "|"]
    for cmd, _ in COMMANDS:
        cells = " | ".join(f"{v[n]['commands'][cmd]['wall_s']['median']:.2f}" for n in names)
        lines.append(f"| `{cmd}` | {cells} |")
    return "\n".join(lines)


def main(args):
    if args.alt_site and not os.path.isdir(os.path.join(args.alt_site, "ml_dtypes")):
        ap.error(f"--alt-site must be a directory holding ml_dtypes, got {args.alt_site!r}")
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    import jax

    variants = {"installed": None}
    if args.alt_site:
        variants["alternative"] = os.path.abspath(args.alt_site)
    versions = {name: version(site) for name, site in variants.items()}
    runs = {name: {c: [] for c, _ in COMMANDS} for name in variants}
    for r in range(args.rounds):
        order = list(variants) if r % 2 == 0 else list(variants)[::-1]
        for cmd, code in COMMANDS:
            for name in order:
                m = measure(code, variants[name])
                runs[name][cmd].append(m)
                print(
                    f"round {r + 1} {cmd:18s} {name:12s} (ml_dtypes {versions[name]}) "
                    f"{m['wall_s']:.2f} s wall, {m['cpu_s']:.2f} CPU s (load {m['load']:.1f})",
                    flush=True,
                )
    out = {
        "benchmark": "startup",
        "rounds": args.rounds,
        "machine": {
            "processor": processor(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "jax": jax.__version__,
        },
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "variants": {},
    }
    for name in variants:
        cmds = {}
        for cmd, _ in COMMANDS:
            xs = runs[name][cmd]
            cmds[cmd] = spread(xs, ("wall_s", "cpu_s"))
            cmds[cmd]["load_max"] = max(x["load"] for x in xs)
        out["variants"][name] = {"ml_dtypes": versions[name], "commands": cmds}
    write_results(args.out, out, markdown(out))


if __name__ == "__main__":
    a = ap.parse_args()
    if a.markdown:
        with open(a.markdown) as f:
            print(markdown(json.load(f)))
    else:
        main(a)
