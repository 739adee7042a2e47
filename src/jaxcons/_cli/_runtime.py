"""Process set-up of the command line: joining a distributed run, and giving JAX one host
device per core (an application may do this; the library never does)."""

from __future__ import annotations

import os


def start_distributed(args) -> bool:
    """Join the other processes if the flags or environment ask for it; True if distributed.

    Must run before any JAX computation. Without a distributed configuration this does nothing
    and returns False.
    """
    from .._distributed import config_from_env, initialize_distributed

    cfg = config_from_env(args.coordinator, args.num_processes, args.process_id, args.dist_timeout)
    if cfg is None or cfg.num_processes == 1:
        return False
    from .._io import native_stdout_to_stderr

    native_stdout_to_stderr()  # Gloo prints on fd 1, where --json - writes the data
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
