"""`jaxcons info`: what this installation runs on: the versions of jaxcons, Python, JAX, jaxlib
and NumPy, JAX's backend and device count (as `jaxcons simulate` sees them: one host device per
CPU core unless `XLA_FLAGS` / `JAX_NUM_CPU_DEVICES` say otherwise), and the native CPU kernel's
status (`jaxcons.native_status()`: whether it is built and which variant runs, or why not)."""

from __future__ import annotations

import platform
import sys

from .._io import check_outputs, stdout_alias, write_json


def register(sub) -> None:
    p = sub.add_parser(
        "info",
        help="versions, devices and the native kernel's status",
        description=__doc__,
    )
    p.add_argument(
        "--json",
        default=None,
        metavar="FILE",
        help="write the record as JSON to FILE ('-': stdout, nothing else printed there)",
    )
    p.set_defaults(func=run)


def collect() -> dict:
    """The record `jaxcons info` prints: versions, backend, devices and `native` (the
    `NativeStatus` as a dict)."""
    import jax
    import jaxlib
    import numpy as np

    from .. import __version__, native_status

    devices = jax.devices()
    return {
        "jaxcons": __version__,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": getattr(jaxlib, "__version__", None) or jax.lib.__version__,
        "numpy": np.__version__,
        "machine": platform.machine(),
        "backend": jax.default_backend(),
        "device_count": len(devices),
        "device_kind": devices[0].device_kind if devices else None,
        "native": native_status().to_dict(),
    }


def _print(rec: dict, out) -> None:
    width = max(len(k) for k in rec)
    for k, v in rec.items():
        if k == "native":
            continue
        print(f"{k:<{width}}  {v}", file=out)
    nat = rec["native"]
    print("native kernel:", file=out)
    for k, v in nat.items():
        shown = ", ".join(v) if isinstance(v, list) else v
        print(f"  {k:<10}  {shown if shown not in (None, '') else '-'}", file=out)


def run(args) -> int:
    from ._runtime import use_all_cpu_cores

    use_all_cpu_cores()  # before JAX's backend starts: the devices `jaxcons simulate` uses
    args.json = stdout_alias(args.json)  # /dev/stdout is "-": nothing else printed there
    check_outputs({"--json": args.json})
    rec = collect()
    if args.json is not None:
        write_json(args.json, rec, "--json")
    if args.json != "-":
        _print(rec, sys.stdout)
    return 0
