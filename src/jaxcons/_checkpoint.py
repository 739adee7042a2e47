"""The checkpoint format of a simulation: the accumulated statistics and the run's fingerprint
in one `.npz` file, written atomically, read back only for the same parameters."""

from __future__ import annotations

import io
import json
import os

import numpy as np

from ._errors import CheckpointError
from ._estimate import StreamingMoments
from ._io import atomic_write_bytes, sigint_held

#: Version of the file layout; a checkpoint of another version is refused.
CHECKPOINT_FORMAT = 3


def save_checkpoint(
    path: str | os.PathLike,
    fingerprint: dict,
    acc: StreamingMoments,
    trajectories: np.ndarray | None,
) -> None:
    """Write the run's state atomically (`np.savez` to memory, temp file, `os.replace`).

    A Ctrl-C during the write takes effect right after it (`sigint_held`): the checkpoint on
    disk is then the new one, and the `KeyboardInterrupt` is the run's own, not an error of
    NumPy's zip writer interrupted half-way (which would read as a failure of the library)."""
    with sigint_held():
        buf = io.BytesIO()
        extra = {} if trajectories is None else {"trajectories": trajectories}
        np.savez(
            buf,
            format=np.array(CHECKPOINT_FORMAT),
            fingerprint=np.array(json.dumps(fingerprint, sort_keys=True)),
            **acc.arrays(),
            **extra,
        )
        atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike, fingerprint: dict, from_arrays=None):
    """Read a checkpoint: `(accumulator, trajectories or None)`, or `None` if `path` does not
    exist. `from_arrays` rebuilds the accumulator (default `StreamingMoments.from_arrays`).

    **Raises:** `CheckpointError` if the file is unreadable or was made with other parameters
    (the message names the differing ones).
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as d:
            data = {k: d[k] for k in d.files}
        fmt = int(data["format"])
        stored = json.loads(str(data["fingerprint"]))
    except Exception as exc:  # noqa: BLE001 - any failure to parse means an unusable file
        # NumPy's own text advises allow_pickle (unsafe, and never what a checkpoint needs)
        why = "not an .npz archive" if "pickle" in str(exc) else str(exc)
        raise CheckpointError(
            f"checkpoint {path!r} is not a readable jaxcons checkpoint ({why}): give a file "
            "that a run with these options wrote, or a path that does not exist yet (a new "
            "checkpoint)"
        ) from None
    if fmt != CHECKPOINT_FORMAT:
        raise CheckpointError(f"checkpoint {path!r} has format {fmt}, expected {CHECKPOINT_FORMAT}")
    want = json.loads(json.dumps(fingerprint, sort_keys=True))
    if stored != want:
        keys = sorted(set(stored) | set(want))
        diff = [k for k in keys if stored.get(k) != want.get(k)]
        details = "; ".join(
            f"{k}: checkpoint {stored.get(k)!r}, now {want.get(k)!r}" for k in diff[:4]
        )
        raise CheckpointError(
            f"checkpoint {path!r} was made with different parameters ({details}); "
            "use another checkpoint file or delete this one"
        )
    traj = data.get("trajectories")
    return (from_arrays or StreamingMoments.from_arrays)(data), traj
