"""Multi-process runs on JAX's distributed runtime (``jax.distributed``), with bounded start-up.

Every process runs the same program. `initialize_distributed` connects them through JAX's
coordination service, selects gloo for CPU collectives, and after that ``jax.devices()`` lists the
devices of all processes: the Monte Carlo drivers spread their paths over all of them and combine
per-block partial sums in a fixed order, so the result is bitwise the single-process one.

JAX itself aborts the process (SIGABRT, a C++ stack trace) when the coordinator cannot be reached
within its timeout. We want a one-line message within a bounded time instead, so we check the
coordinator's TCP port first (processes other than 0) and arm a watchdog around the call.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import sys
import threading
import time

from ._errors import DistributedError as DistributedError


@dataclasses.dataclass(frozen=True)
class DistributedConfig:
    """Where the coordinator is, how many processes take part, and which one this is."""

    coordinator_address: str
    num_processes: int
    process_id: int
    timeout_s: float = 60.0

    def __post_init__(self):
        if self.num_processes < 1:
            raise DistributedError(f"num_processes must be >= 1, got {self.num_processes}")
        if not (0 <= self.process_id < self.num_processes):
            raise DistributedError(
                f"process_id must lie in [0, {self.num_processes - 1}] for num_processes = "
                f"{self.num_processes}, got {self.process_id}"
            )
        if not (self.timeout_s > 0):
            raise DistributedError(f"timeout must be > 0 seconds, got {self.timeout_s}")
        host, _, port = self.coordinator_address.rpartition(":")
        if not host or not port.isdigit() or not (0 < int(port) < 65536):
            raise DistributedError(
                "coordinator address must be HOST:PORT with PORT in [1, 65535], got "
                f"{self.coordinator_address!r}"
            )

    @property
    def host(self) -> str:
        return self.coordinator_address.rpartition(":")[0].strip("[]")

    @property
    def port(self) -> int:
        return int(self.coordinator_address.rpartition(":")[2])


def config_from_env(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    timeout_s: float | None = None,
    environ=None,
) -> DistributedConfig | None:
    """Resolve the configuration from arguments, then the usual environment variables.

    Environment: ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, and
    ``JAXCONS_DIST_TIMEOUT`` (seconds). Returns ``None`` for a single-process run (no coordinator
    and at most one process). A partial configuration is an error naming what is missing.
    """
    env = os.environ if environ is None else environ

    def _int(value, name):
        if value is None or value == "":
            return None
        try:
            return int(value)
        except (TypeError, ValueError):
            raise DistributedError(f"{name} must be an integer, got {value!r}") from None

    addr = coordinator_address or env.get("JAX_COORDINATOR_ADDRESS") or None
    nproc = (
        num_processes
        if num_processes is not None
        else _int(env.get("JAX_NUM_PROCESSES"), "JAX_NUM_PROCESSES")
    )
    pid = (
        process_id if process_id is not None else _int(env.get("JAX_PROCESS_ID"), "JAX_PROCESS_ID")
    )
    if timeout_s is None:
        raw = env.get("JAXCONS_DIST_TIMEOUT")
        try:
            timeout_s = float(raw) if raw else 60.0
        except ValueError:
            raise DistributedError(
                f"JAXCONS_DIST_TIMEOUT must be a number of seconds, got {raw!r}"
            ) from None
    if addr is None and (nproc is None or nproc == 1) and pid in (None, 0):
        return None
    missing = [
        name
        for name, v in (
            ("coordinator address (--coordinator / JAX_COORDINATOR_ADDRESS)", addr),
            ("number of processes (--num-processes / JAX_NUM_PROCESSES)", nproc),
            ("process id (--process-id / JAX_PROCESS_ID)", pid),
        )
        if v is None
    ]
    if missing:
        raise DistributedError(
            "incomplete distributed configuration: missing " + "; ".join(missing)
        )
    return DistributedConfig(addr, nproc, pid, timeout_s)


def _wait_for_port(host: str, port: int, deadline: float) -> bool:
    while True:
        try:
            with socket.create_connection((host, port), timeout=1.0):
                return True
        except OSError:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.2)


def initialize_distributed(config: DistributedConfig) -> None:
    """Start JAX's distributed runtime for `config`, or fail within ``config.timeout_s``.

    Must be called before any JAX computation in the process. Selects gloo CPU collectives.
    Raises `DistributedError` for an unreachable coordinator or a mismatched number of
    processes; a start-up that hangs past the timeout ends the process with exit status 3 and a
    one-line message (JAX's own failure path would abort with a stack trace).
    """
    import jax

    if config.num_processes == 1:
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    deadline = time.monotonic() + config.timeout_s
    if config.process_id != 0 and not _wait_for_port(config.host, config.port, deadline):
        raise DistributedError(
            f"cannot reach the coordinator at {config.coordinator_address} within "
            f"{config.timeout_s:g} s (is process 0 running, and is the address right?)"
        )
    done = threading.Event()

    def _watchdog():
        if not done.wait(max(deadline - time.monotonic(), 0.0) + 1.0):
            sys.stderr.write(
                f"jaxcons: error: distributed start-up timed out after {config.timeout_s:g} s: "
                f"not all {config.num_processes} processes joined the coordinator at "
                f"{config.coordinator_address} (check --num-processes and --process-id on "
                "every process)\n"
            )
            sys.stderr.flush()
            os._exit(3)

    threading.Thread(target=_watchdog, daemon=True).start()
    try:
        jax.distributed.initialize(
            coordinator_address=config.coordinator_address,
            num_processes=config.num_processes,
            process_id=config.process_id,
            # JAX's own deadline comes after ours, so our message is the one that shows.
            initialization_timeout=int(config.timeout_s) + 30,
        )
    finally:
        done.set()
    if jax.process_count() != config.num_processes:
        raise DistributedError(
            f"this process expected {config.num_processes} processes but the runtime has "
            f"{jax.process_count()}"
        )


def is_main_process() -> bool:
    """True on process 0 (the one that writes results, checkpoints and progress)."""
    import jax

    return jax.process_index() == 0


def check_same_everywhere(fingerprint: str) -> None:
    """Raise `DistributedError` unless every process passes the same `fingerprint` string.

    Guards against processes started with different arguments (model, seed, paths...).
    """
    import hashlib

    import jax
    import numpy as np

    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    digest = np.frombuffer(hashlib.sha256(fingerprint.encode()).digest()[:8], dtype=np.int32)
    allv = np.asarray(multihost_utils.process_allgather(digest))
    if not np.all(allv == allv[0]):
        raise DistributedError(
            "the processes were started with different run parameters (model, schedule, paths, "
            "seed...): every process must run the same command"
        )


def fetch(x):
    """A (possibly multi-process) `jax.Array` as a NumPy array on every process.

    Fully addressable arrays are copied to the host; an array spanning devices of several
    processes is gathered with `multihost_utils.process_allgather` (the same numbers everywhere).
    """
    import numpy as np

    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def broadcast_from_main(tree):
    """Process 0's value of a pytree of NumPy arrays/scalars, on every process."""
    import jax

    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils

    return multihost_utils.broadcast_one_to_all(tree)
