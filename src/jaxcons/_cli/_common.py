"""Argument parsing shared by the subcommands: graph, model, schedule, output."""

from __future__ import annotations

import argparse
import os

from .._errors import InputError
from .._graph import Graph, from_spec
from .._network import IIDModel, MarkovModel
from .._schedule import Schedule


def parse_floats(text: str, what: str) -> list[float]:
    try:
        vals = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise InputError(
            f"{what} must be a comma-separated list of numbers, got {text!r}"
        ) from None
    if not vals:
        raise InputError(f"{what} must not be empty")
    return vals


def scalar_or_list(text: str, what: str):
    vals = parse_floats(text, what)
    return vals[0] if len(vals) == 1 else vals


def add_graph_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--graph",
        default="paper4",
        help="paper4, cycle:N, complete:N, path:N, star:N, er:N:P:SEED, or a CSV/JSON edge list "
        "(default: paper4)",
    )
    p.add_argument("--weights", default=None, help="per-edge weights, comma-separated")


def add_model_args(p: argparse.ArgumentParser) -> None:
    add_graph_args(p)
    p.add_argument("--model", choices=["iid", "markov"], default="iid")
    p.add_argument(
        "--q",
        default="0.5",
        help="i.i.d.: on-probability; Markov: recovery probability. A scalar or one per edge "
        "(comma-separated). Default 0.5",
    )
    p.add_argument("--q-node", default=None, help="i.i.d. only: one on-probability per node")
    p.add_argument("--p", default=None, help="Markov: failure probability, scalar or per edge")
    p.add_argument(
        "--init",
        default="stationary",
        help="Markov initial edge state: stationary, on, off, or per-edge probabilities",
    )


def add_schedule_args(p: argparse.ArgumentParser, required: bool = False) -> None:
    p.add_argument("--tau", type=float, default=None if required else 1.0, help="sampling interval")
    p.add_argument(
        "--tau-seq", default=None, help="periodic sequence tau_0,tau_1,... (overrides --tau)"
    )
    p.add_argument(
        "--variant",
        choices=["plain", "exp"],
        default="plain",
        help="exp: Remark 1's 1 - exp(-tau) in place of tau",
    )


def graph_from_args(args) -> Graph:
    g = from_spec(args.graph)
    if getattr(args, "weights", None):
        g = g.with_weights(parse_floats(args.weights, "--weights"))
    return g


def model_from_args(args, graph: Graph | None = None):
    g = graph_from_args(args) if graph is None else graph
    if args.model == "iid":
        if args.p is not None:
            raise InputError("--p is only for --model markov")
        if args.q_node is not None:
            return IIDModel(g, q_node=parse_floats(args.q_node, "--q-node"))
        return IIDModel(g, scalar_or_list(args.q, "--q"))
    if args.p is None:
        raise InputError("--model markov needs --p (failure probability in (0, 1))")
    if args.q_node is not None:
        raise InputError("--q-node is only for --model iid")
    init = args.init
    if init not in ("stationary", "on", "off"):
        init = scalar_or_list(init, "--init")
    return MarkovModel(g, scalar_or_list(args.p, "--p"), scalar_or_list(args.q, "--q"), init=init)


def schedule_from_args(args) -> Schedule:
    if getattr(args, "tau_seq", None):
        return Schedule(parse_floats(args.tau_seq, "--tau-seq"), variant=args.variant)
    if args.tau is None:
        raise InputError("--tau is required")
    return Schedule(args.tau, variant=args.variant)


def add_distributed_args(p: argparse.ArgumentParser) -> None:
    """Flags of a multi-process run on JAX's distributed runtime (see README, "Scale out")."""
    g = p.add_argument_group(
        "multi-process (jax.distributed)",
        "run the same command on every process; defaults come from JAX_COORDINATOR_ADDRESS, "
        "JAX_NUM_PROCESSES, JAX_PROCESS_ID; only process 0 writes results and progress",
    )
    g.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="address of process 0's coordination service",
    )
    g.add_argument("--num-processes", type=int, default=None)
    g.add_argument("--process-id", type=int, default=None)
    g.add_argument(
        "--dist-timeout",
        type=float,
        default=None,
        metavar="SECONDS",
        help="give up joining the other processes after this long (default 60)",
    )


def start_distributed(args) -> bool:
    """Join the other processes if the flags or environment ask for it; True if distributed.

    Must run before any JAX computation. Without a distributed configuration this does nothing
    and returns False.
    """
    from .._distributed import config_from_env, initialize_distributed

    cfg = config_from_env(args.coordinator, args.num_processes, args.process_id, args.dist_timeout)
    if cfg is None or cfg.num_processes == 1:
        return False
    initialize_distributed(cfg)
    return True


def is_main_process() -> bool:
    import jax

    return jax.process_index() == 0


def use_all_cpu_cores() -> None:
    """Give JAX one host device per CPU core, so the simulator spreads its paths over the cores.

    An application may do this (the library never does): it must happen before JAX's backend
    starts, and it is skipped when the user set `XLA_FLAGS`/`JAX_NUM_CPU_DEVICES` themselves or
    the backend is already up.
    """
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "") or os.environ.get(
        "JAX_NUM_CPU_DEVICES"
    ):
        return
    import jax

    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return
    except Exception:  # noqa: BLE001 - private API moved: be conservative
        return
    try:
        jax.config.update("jax_num_cpu_devices", max(1, os.cpu_count() or 1))
    except Exception:  # noqa: BLE001
        pass
