"""`reproduce`: run every experiment (the paper's and two beyond it), figures, report.

The data path is one way: size preset -> experiment (public analysis API only) -> rows of the table
and one figure per experiment -> `report.md`, `report.json`, one `<experiment>.json` with the data
behind each figure. Every file is written atomically, so an interrupted run leaves no half-written
file behind.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import time
from collections.abc import Callable

from .._errors import InputError
from .._io import atomic_write_text, dumps, prepare_folder
from .._version import __version__
from . import almost_sure, api, cycles_iid, cycles_markov, design, section61
from .report import FigureEntry, Row, text_table, write_report
from .sizes import SIZES, ReproductionSize, reproduction_size

#: The experiments in report order. Each module has `NAME`, `TITLE`, `FILE`, `compute(size)`,
#: `rows(data)`, `caption(data)` and `draw(data, path)`.
EXPERIMENTS = (section61, cycles_iid, cycles_markov, almost_sure, design)

#: What the paper gets wrong or leaves loose, and what we reproduce instead.
NOTES = [
    "Theorems 2 and 3 and the summary table say mean-square consensus holds iff tau <= tau_dagger; "
    "at tau = tau_dagger itself rho = 1 and E||d||^2 does not tend to 0, so the condition is "
    "tau < tau_dagger. The paper's 'tau <= 1.07' for Section 6.1 is also rounded the wrong way: "
    "tau_dagger = 1.06886 and rho(1.07) > 1 (see the table).",
    "Section 6.2's text gives p = 0.4, q = 0.7 for the Markov model; Figure 6's caption gives "
    "p = 0.6, q = 0.9. Only the caption's values have stationary on-probability 0.6, which the "
    "text says matches the i.i.d. q = 0.6; we reproduce the caption's values.",
    "The captions of Figures 5 and 6 call their N = 3 example intervals 'divergence and "
    "convergence respectively' in the wrong order: the smaller tau of each pair converges "
    "(table rows 'N = 3 runs').",
    "Theorem 5's tau_natural (and Theorem 7's) is infinite for every graph with N >= 3: the "
    "condition behind tau_sharp can never hold for a single-edge subgraph. The true almost-sure "
    "boundary is tau_as, where the top Lyapunov exponent changes sign (figure 'beyond the paper').",
    "Plain Monte Carlo means of X^2 near or above the mean-square threshold are heavy-tailed: the "
    "relative variance of one path grows geometrically in k, a few paths carry the mean, it is "
    "typically below the truth and its standard error understates its error (more paths barely "
    "help). The moments in this report come from the guided importance-sampling estimator "
    "(`jaxcons.simulate(estimator='guided')`, docs/theory/guided.md), whose relative error stays "
    "bounded at every step; plain Monte Carlo is shown beside it, and both are checked against "
    "the exact E||d(k)||^2 and the bracket [E||d||^2/N, 2 E||d||^2] of the second-moment "
    "recursion.",
]


@dataclasses.dataclass
class Reproduction:
    """What `reproduce` wrote.

    **Attributes:**

    - `out`: the output folder.
    - `size`: the size preset used.
    - `rows`: the table (`jaxcons.reproduce.report.Row`: key, quantity, paper, ours, how, value).
    - `figures`: the figures, each with its file name relative to `out` and caption.
    - `report_md`, `report_json`: paths of the report files.
    - `data`: experiment name -> the data behind its rows and figure (NumPy arrays and floats).
    - `timings`: experiment name -> wall seconds.
    """

    out: str
    size: ReproductionSize
    rows: list[Row]
    figures: list[FigureEntry]
    report_md: str
    report_json: str
    data: dict
    timings: dict[str, float]

    def row(self, key: str) -> Row:
        """The row with `key`; `KeyError` naming the keys if there is none."""
        for r in self.rows:
            if r.key == key:
                return r
        raise KeyError(f"no row {key!r}; rows: {[r.key for r in self.rows]}")

    def table(self) -> str:
        """The table as plain text (what `jaxcons reproduce` prints)."""
        return text_table(self.rows)


def reproduce(
    out: str | os.PathLike,
    size: str | ReproductionSize = "default",
    *,
    only: tuple[str, ...] | None = None,
    log: Callable[[str], None] | None = None,
) -> Reproduction:
    """Reproduce the paper's numerical section: figures (PNG), `report.md`, `report.json`.

    **Arguments:**

    - `out`: output folder (created if needed, after the other arguments are checked).
    - `size`: `"tiny"` (seconds; the test suite), `"default"` (a few minutes on 2 cores; what
      `make demo` runs) or `"full"` (the paper's 10^6 paths and the largest N), or a
      `ReproductionSize`.
    - `only`: a subset of the experiment names (`"section61"`, `"cycles_iid"`, `"cycles_markov"`,
      `"almost_sure"`, `"design"`); all by default.
    - `log`: called with one line of progress per step (`None`: silent).

    **Returns:** a `Reproduction`. Every number in the "ours" column is computed in this call by
    the public analysis functions of `jaxcons`; none is typed in. The computations run with
    64-bit floats enabled (the thresholds are defined to 1e-5 and need them); the global setting
    is restored afterwards.

    **Raises:** `InputError` for an unknown size or experiment name, or an `out` that is a file
    (before any file or folder is made). A run that fails removes the files it wrote and the
    folder if it made it.
    """
    sz = reproduction_size(size)
    names = [m.NAME for m in EXPERIMENTS]
    if only is not None:
        bad = [n for n in only if n not in names]
        if bad:
            raise InputError(f"only must name experiments among {names}, got {bad}")
    out = os.fspath(out)
    created = prepare_folder(out)  # a file, a read-only folder or file system: refused now
    written: list[str] = []
    try:
        return _run(out, sz, only, log or (lambda _msg: None), written)
    except BaseException:  # a failed run leaves no partial file and no folder it created
        for p in written:
            if os.path.exists(p):
                os.remove(p)
        if created and os.path.isdir(out) and not os.listdir(out):
            os.rmdir(out)
        raise


def _run(out: str, sz: ReproductionSize, only, say, written: list[str]) -> Reproduction:
    import jax

    rows: list[Row] = []
    figures: list[FigureEntry] = []
    data_all: dict = {}
    timings: dict[str, float] = {}
    t_all = time.perf_counter()
    with jax.enable_x64(True):
        for mod in EXPERIMENTS:
            if only is not None and mod.NAME not in only:
                continue
            say(f"[{mod.NAME}] {mod.TITLE} ...")
            t0 = time.perf_counter()
            data = mod.compute(sz, log=say)
            rows.extend(mod.rows(data))
            path = os.path.join(out, mod.FILE)
            mod.draw(data, path)
            written.append(path)
            figures.append(FigureEntry(mod.NAME, mod.FILE, mod.TITLE, mod.caption(data)))
            atomic_write_text(os.path.join(out, f"{mod.NAME}.json"), dumps(data) + "\n")
            written.append(os.path.join(out, f"{mod.NAME}.json"))
            data_all[mod.NAME] = data
            timings[mod.NAME] = time.perf_counter() - t0
            say(f"[{mod.NAME}] done in {timings[mod.NAME]:.1f} s -> {path}")
    timings["total"] = time.perf_counter() - t_all

    header = {
        "command": f"jaxcons reproduce --out {out} --size {sz.name}",
        "size preset": f"{sz.name} ({_size_summary(sz)})",
        "jaxcons": __version__,
        "jax": jax.__version__,
        "python": sys.version.split()[0],
        "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores",
        "seed": sz.seed,
        "estimators": "moments from jaxcons.simulate(estimator='guided'), plain Monte Carlo "
        "beside them"
        if api.has_guided()
        else "moments from plain Monte Carlo (this build has no guided estimator)",
    }
    md, js = write_report(out, rows, figures, header=header, notes=NOTES, timings=timings)
    return Reproduction(out, sz, rows, figures, md, js, data_all, timings)


def _size_summary(sz: ReproductionSize) -> str:
    return (
        f"Section 6.1: {sz.s61_paths} paths x {sz.s61_steps} steps; cycles i.i.d. N = "
        f"{sz.cycle_iid_ns[0]}..{sz.cycle_iid_ns[-1]}; Markov N = {sz.cycle_markov_ns[0]}.."
        f"{sz.cycle_markov_ns[-1]}; Lyapunov {sz.lyap_taus} taus x {sz.lyap_paths} paths x "
        f"{sz.lyap_steps} steps"
    )


__all__ = ["EXPERIMENTS", "NOTES", "Reproduction", "SIZES", "reproduce"]
