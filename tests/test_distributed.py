"""Scale-out: several host devices and several processes on jax.distributed give the same bits.

The multi-process tests launch real processes on 127.0.0.1 (bounded in time, killed on failure).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

from jaxcons._cli import main
from jaxcons._distributed import DistributedConfig, DistributedError, config_from_env

JAXCONS = [sys.executable, "-m", "jaxcons"]
SIM = (
    "simulate --graph paper4 --q 0.5 --tau 1.0 --x0 5,2,1,1 --paths 5001 --steps 12 --seed 7 "
    "--chunk-size 2048 --quiet"
).split()


def _free_ports(k: int) -> list[int]:
    """`k` distinct free ports (all bound at once, then released)."""
    socks = [socket.socket() for _ in range(k)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _env(devices: int) -> dict:
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"))
    }
    env["JAX_NUM_CPU_DEVICES"] = str(devices)
    env["JAX_PLATFORMS"] = "cpu"
    return env


def _dist(port: int, nproc: int, pid: int, timeout: float = 60) -> list[str]:
    """The distributed flags of one process."""
    return [
        "--coordinator",
        f"127.0.0.1:{port}",
        "--num-processes",
        str(nproc),
        "--process-id",
        str(pid),
        "--dist-timeout",
        f"{timeout:g}",
    ]


class _Group:
    """Commands started together; `wait()` gives `(returncode, stdout, stderr)` per command
    (bounded: the rest are killed on timeout) and `seconds`, from the start to the last exit.
    `files`: the paths the commands write."""

    def __init__(self, cmds, env, timeout=180, files=()):
        self.files = list(files)
        self.t0 = time.monotonic()
        self.procs = [
            subprocess.Popen(c, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for c in cmds
        ]
        self.outs = [None] * len(cmds)
        self.ends = [None] * len(cmds)
        self.threads = [
            threading.Thread(target=self._collect, args=(i,), daemon=True) for i in range(len(cmds))
        ]
        for t in self.threads:
            t.start()
        self.deadline = self.t0 + timeout

    def _collect(self, i):
        out, err = self.procs[i].communicate()
        self.ends[i] = time.monotonic()
        self.outs[i] = (self.procs[i].returncode, out, err)

    def wait(self):
        try:
            for t in self.threads:
                t.join(timeout=max(1.0, self.deadline - time.monotonic()))
        finally:
            self.kill()
        for t in self.threads:
            t.join()
        self.seconds = max(self.ends) - self.t0
        return self.outs

    def kill(self):
        for p in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()


# steps and burn-in multiples of the renormalisation period: one scan each, a smaller program
LYA = (
    "lyapunov --graph paper4 --q 0.5 --tau 1.2 --paths 1001 --steps 192 --burn-in 192 --seed 3"
).split()


def _pair(argv, port, tmp, name, env):
    """The two processes of one run, each asked for `--json`."""
    files = [tmp / f"{name}{i}.json" for i in range(2)]
    cmds = [JAXCONS + argv + _dist(port, 2, i) + ["--json", str(files[i])] for i in range(2)]
    return _Group(cmds, env, files=files)


@pytest.fixture(scope="module")
def groups(tmp_path_factory):
    """Every multi-process run of this module, started at once (their time is mostly start-up
    and waiting on each other, which overlaps); each test waits for its own."""
    tmp = tmp_path_factory.mktemp("dist")
    ports = dict(zip(("sim", "lya", "mis", "unreachable", "missing"), _free_ports(5), strict=True))
    env = _env(1)
    mismatched = []
    for i, paths in enumerate(("5001", "6001")):
        argv = list(SIM)
        argv[argv.index("--paths") + 1] = paths
        mismatched.append(JAXCONS + argv + _dist(ports["mis"], 2, i))
    started = {
        "sim": _pair(SIM, ports["sim"], tmp, "p", env),
        "lya": _pair(LYA, ports["lya"], tmp, "l", env),
        "mismatched": _Group(mismatched, env),
        # nothing listens on that port
        "unreachable": _Group([JAXCONS + SIM + _dist(ports["unreachable"], 2, 1, 1)], env, 60),
        "missing": _Group([JAXCONS + SIM + _dist(ports["missing"], 2, 0, 1)], env, 60),
    }
    yield started
    for g in started.values():
        g.kill()


# ---------------------------------------------------------------------------- configuration
def test_config_from_env_and_flags():
    assert config_from_env(environ={}) is None
    cfg = config_from_env(
        environ={
            "JAX_COORDINATOR_ADDRESS": "127.0.0.1:1234",
            "JAX_NUM_PROCESSES": "2",
            "JAX_PROCESS_ID": "1",
        }
    )
    assert (cfg.host, cfg.port, cfg.num_processes, cfg.process_id) == ("127.0.0.1", 1234, 2, 1)
    # Flags win over the environment.
    cfg = config_from_env("localhost:99", 4, 3, 5.0, environ={"JAX_NUM_PROCESSES": "2"})
    assert (cfg.num_processes, cfg.process_id, cfg.timeout_s) == (4, 3, 5.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(coordinator_address="127.0.0.1:1", num_processes=2), "missing process id"),
        (dict(num_processes=2, process_id=0), "missing coordinator address"),
        (
            dict(coordinator_address="127.0.0.1:1", num_processes=2, process_id=2),
            r"process_id must lie in \[0, 1\]",
        ),
        (dict(coordinator_address="nohostport", num_processes=2, process_id=0), "HOST:PORT"),
        (
            dict(coordinator_address="h:70000", num_processes=2, process_id=0),
            r"PORT in \[1, 65535\]",
        ),
        (
            dict(coordinator_address="h:1", num_processes=0, process_id=0),
            "num_processes must be >= 1",
        ),
        (
            dict(coordinator_address="h:1", num_processes=2, process_id=0, timeout_s=0),
            "timeout must be > 0",
        ),
    ],
)
def test_config_errors(kwargs, match):
    with pytest.raises(DistributedError, match=match):
        config_from_env(environ={}, **kwargs)


def test_env_errors():
    with pytest.raises(DistributedError, match="JAX_NUM_PROCESSES must be an integer"):
        config_from_env(environ={"JAX_NUM_PROCESSES": "two"})
    with pytest.raises(DistributedError, match="JAXCONS_DIST_TIMEOUT must be a number"):
        config_from_env("h:1", 2, 0, environ={"JAXCONS_DIST_TIMEOUT": "soon"})
    DistributedConfig("[::1]:80", 1, 0)  # an IPv6 host is fine


# --------------------------------------------------------------------- processes and devices
def test_two_processes_equal_one_process_bitwise(groups, tmp_path):
    """2 processes x 1 device == 1 process x 1 device, bit for bit (5001 paths: padded)."""
    # (1, 2 and 4 devices in one process are compared in test_simulate.py.) The one-process
    # reference runs in this process, while the others run: one CPU device, as in them.
    single_path = tmp_path / "single.json"
    assert main(SIM + ["--json", str(single_path)]) == 0
    single = json.loads(single_path.read_text())
    group = groups["sim"]
    outs = group.files
    for rc, _, err in group.wait():
        assert rc == 0, err[-2000:]
    assert outs[0].exists() and not outs[1].exists()  # only process 0 writes
    multi = json.loads(outs[0].read_text())
    assert (single["metadata"]["devices"], multi["metadata"]["devices"]) == (1, 2)
    for key in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "frac_below_eps"):
        assert [r[key] for r in multi["data"]] == [r[key] for r in single["data"]], key
    assert [r["exact_d2"] for r in multi["data"]] == [r["exact_d2"] for r in single["data"]]


def test_unreachable_coordinator_fails_fast_with_a_message(groups):
    g = groups["unreachable"]
    ((rc, out, err),) = g.wait()
    assert g.seconds < 45
    assert rc == 2
    assert "cannot reach the coordinator at 127.0.0.1" in err
    assert "Traceback" not in err


def test_missing_peers_time_out_with_a_message(groups):
    """Process 0 started for 2 processes, the other never comes: a bounded, explained failure."""
    g = groups["missing"]
    ((rc, out, err),) = g.wait()
    assert g.seconds < 45
    assert rc == 3
    assert "distributed start-up timed out after 1 s" in err
    assert "not all 2 processes joined" in err


def test_mismatched_runs_are_refused(groups):
    for rc, _, err in groups["mismatched"].wait():
        assert rc == 2
        assert "started with different run parameters" in err


def test_lyapunov_two_processes_equal_one_process_bitwise(groups, tmp_path):
    single = tmp_path / "single.json"
    assert main(LYA + ["--json", str(single)]) == 0  # in this process, on its one device
    group = groups["lya"]
    outs = group.files
    for rc, _, err in group.wait():
        assert rc == 0, err[-2000:]
    assert outs[0].exists() and not outs[1].exists()
    a, b = json.loads(outs[0].read_text()), json.loads(single.read_text())
    for key in ("lyapunov", "se", "frac_exact_consensus"):
        assert a[key] == b[key], key
