"""Section 6.1 / Figure 2: `paper4`, i.i.d. q = 0.5, x0 = [5, 2, 1, 1], tau = 1 and tau = 1.14.

`E[X²(k)]` three ways: the guided importance-sampling estimator (the reported numbers), plain
Monte Carlo beside it (the paper's method, to show where it fails) and the exact bracket
`[E||d(k)||²/N, 2 E||d(k)||²]` from the second-moment recursion (Proposition 1). `demo` runs this
experiment alone at chosen sizes; it is what `jaxcons demo` prints.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import jaxcons as jc

from .._io import prepare_folder, write_json
from .._validate import check_int
from . import api
from .report import Row, fmt, fmt_pm

NAME = "section61"
TITLE = "Figure 2 (Section 6.1): E[X²(k)] on the paper's 4-node graph"
FILE = "figure2_section61.png"

Q = 0.5
X0 = (5.0, 2.0, 1.0, 1.0)
TAUS = (1.0, 1.14)
TAU_PAPER = 1.07  # the paper's rounded threshold, at which we evaluate rho
#: What the paper says happens at each tau (its Figure 2).
PAPER_VERDICT = {1.0: "converges", 1.14: "diverges"}
DASH_NOT_IN_PAPER = "— (not in the paper)"


def _compute(
    *, paths: int, guided_paths: int, steps: int, seed: int, keep: int, log=None, results=None
) -> dict:
    model = jc.IIDModel(jc.paper4(), Q)
    td = api.tau_dagger(model)
    runs = []
    for i, tau in enumerate(TAUS):
        if log:
            log(
                f"  simulate paper4 q={Q} tau={tau}: guided {guided_paths} paths, plain "
                f"{paths} paths, {steps} steps"
            )
        runs.append(
            api.moment_runs(
                model,
                tau,
                X0,
                steps=steps,
                seed=seed + i,
                plain_paths=paths,
                guided_paths=guided_paths,
                keep_paths=keep,
                results=results,
            )
        )
    return {
        "graph": "paper4",
        "q": Q,
        "x0": list(X0),
        "paths": paths,
        "guided_paths": guided_paths,
        "steps": steps,
        "tau_dagger": td["value"],
        "tau_dagger_method": td["method"],
        "rho_at_paper_value": api.rho(model, TAU_PAPER),
        "runs": runs,
    }


def compute(size, log=None) -> dict:
    return _compute(
        paths=size.s61_paths,
        guided_paths=size.s61_guided_paths,
        steps=size.s61_steps,
        seed=size.seed,
        keep=size.s61_keep,
        log=log,
    )


def _estimator_how(series, paths: int) -> str:
    name = series["estimator"]
    what = "guided importance sampling" if name == "guided" else "plain Monte Carlo"
    return f"jaxcons.simulate(estimator={name!r}): {what}, {paths} paths (mean ± 1 s.e.)"


def rows(d) -> list[Row]:
    K = d["steps"]
    out = [
        Row(
            "s61.tau_dagger",
            "Sec. 6.1: mean-square threshold tau_dagger (paper4, q = 0.5)",
            "tau <= 1.07",
            fmt(d["tau_dagger"], 6),
            f"jaxcons.tau_dagger ({d['tau_dagger_method']})",
            d["tau_dagger"],
        ),
        Row(
            "s61.rho_at_1.07",
            "Sec. 6.1: rho(E[W⊗W](J⊗J)) at tau = 1.07",
            "≤ 1 (1.07 claimed to converge)",
            fmt(d["rho_at_paper_value"], 6),
            "jaxcons.spectral_radius; > 1 means tau = 1.07 diverges",
            d["rho_at_paper_value"],
        ),
    ]
    for run in d["runs"]:
        tau = run["tau"]
        verdict = PAPER_VERDICT[tau]
        lo, hi = float(run["exact_X2_lo"][K]), float(run["exact_X2_hi"][K])
        out.append(
            Row(
                f"s61.rho_{tau}",
                f"Sec. 6.1: rho at tau = {tau}",
                f"E[X²] {verdict}",
                fmt(run["rho"], 6),
                "jaxcons.spectral_radius (< 1: converges, > 1: diverges)",
                run["rho"],
            )
        )
        g = run["guided"]
        if g is not None:
            mc, se = float(g["mean_X2"][K]), float(g["se_X2"][K])
            out.append(
                Row(
                    f"s61.guided_X2_{tau}",
                    f"Sec. 6.1: E[X²({K})] at tau = {tau}, guided estimator",
                    f"{verdict} (Figure 2)",
                    fmt_pm(mc, se),
                    _estimator_how(g, g["paths"]),
                    {"mean": mc, "se": se},
                )
            )
            z = run["guided_max_abs_z"]
            out.append(
                Row(
                    f"s61.guided_z_{tau}",
                    f"Sec. 6.1: guided E||d(k)||² against the exact value at tau = {tau}",
                    DASH_NOT_IN_PAPER,
                    f"max |z| = {fmt(z, 3)} over k = 1..{K}",
                    "z = (estimate - exact E||d(k)||²) / s.e.; |z| < 4 at every k is agreement",
                    z,
                )
            )
        p = run["plain"]
        mc, se = float(p["mean_X2"][K]), float(p["se_X2"][K])
        at = run["plain_outside_at"]
        where = "inside the exact bracket at every k" if at is None else f"leaves it at k = {at}"
        out.append(
            Row(
                f"s61.mc_X2_{tau}",
                f"Sec. 6.1: E[X²({K})] at tau = {tau}, plain Monte Carlo",
                f"{verdict} (Figure 2, 10^6 paths)",
                fmt_pm(mc, se),
                _estimator_how(p, d["paths"]) + f"; {where}",
                {"mean": mc, "se": se, "outside_at": at},
            )
        )
        out.append(
            Row(
                f"s61.exact_X2_{tau}",
                f"Sec. 6.1: exact bracket for E[X²({K})] at tau = {tau}",
                DASH_NOT_IN_PAPER,
                f"[{fmt(lo)}, {fmt(hi)}]",
                "exact E||d(k)||² from the second-moment recursion: [E||d||²/N, 2 E||d||²]",
                {"lo": lo, "hi": hi},
            )
        )
    return out


def _where(at, K: int) -> str:
    return f"stays within it at every k ≤ {K}" if at is None else f"leaves it at k = {at}"


def caption(d) -> str:
    K = d["steps"]
    parts = []
    for run in d["runs"]:
        s = f"at tau = {run['tau']} the plain mean {_where(run['plain_outside_at'], K)}"
        if run["guided"] is not None:
            s += f" and the guided one {_where(run['guided_outside_at'], K)}"
        parts.append(s)
    guided = d["runs"][0]["guided"] is not None
    lead = (
        f"E[X²(k)] on `paper4` (i.i.d. q = {d['q']}, x0 = {d['x0']}), k = 0..{K}: the guided "
        f"importance-sampling estimate from {d['guided_paths']} paths (solid, ± 2 standard "
        f"errors shaded), plain Monte Carlo from {d['paths']} paths (dotted, ± 2 s.e.), "
        if guided
        else f"E[X²(k)] on `paper4` (i.i.d. q = {d['q']}, x0 = {d['x0']}), k = 0..{K}: plain "
        f"Monte Carlo from {d['paths']} paths (± 2 standard errors shaded), "
    )
    return (
        lead + "the exact bracket [E||d(k)||²/N, 2 E||d(k)||²] from the second-moment recursion "
        "(grey band between dashed lines) and a few single paths (thin grey lines). tau = 1 (top) "
        f"converges and tau = 1.14 (bottom) diverges: Theorem 2 with tau_dagger = "
        f"{fmt(d['tau_dagger'], 6)} (the paper: 1.07). Against the exact bracket, "
        + "; ".join(parts)
        + ". Above tau_dagger the plain mean is carried by rare paths: typically below the "
        "truth, with a standard error that understates its error."
    )


def draw(d, path) -> None:
    from .figures import figure2

    figure2(d, path)


# ---------------------------------------------------------------------------------- demo
@dataclasses.dataclass
class Demo:
    """What `demo` computed and wrote.

    **Attributes:**

    - `data`: the experiment's data (as `reproduce` writes to `section61.json`).
    - `figure`: the PNG path (`DIR/demo.png`, the same drawing as Figure 2 of `reproduce`).
    - `json_files`: one `SimulationResult` JSON per run: `demo_tau<tau>.json` (guided, or plain
      where this build has no guided estimator) and `demo_tau<tau>_plain.json`.
    """

    data: dict
    figure: str
    json_files: list[str]

    def table(self, every: int | None = None) -> str:
        """The per-step table as text: for each tau, guided and plain `E[X²(k)]` with their
        standard errors and the exact bracket, every `every` steps (default: about 25 rows)."""
        d = self.data
        K = d["steps"]
        every = every or max(1, K // 25)
        lines = [
            f"paper4, i.i.d. q = {d['q']}, x0 = [5, 2, 1, 1], k = 0..{K}; tau_dagger = "
            f"{d['tau_dagger']:.6f}",
            f"E[X^2(k)]: guided estimator ({d['guided_paths']:,} paths), plain Monte Carlo "
            f"({d['paths']:,} paths), exact bracket [E||d||^2/N, 2 E||d||^2]",
        ]
        for run in d["runs"]:
            g, p = run["guided"], run["plain"]
            verdict = "converges" if run["rho"] < 1 else "diverges"
            lines += [
                "",
                f"tau={run['tau']:g} (rho = {run['rho']:.6f}, {verdict})",
                f"{'k':>4s}  {'guided':>12s}  {'s.e.':>9s}  {'plain':>12s}  {'s.e.':>9s}  "
                f"{'exact lo':>11s}  {'exact hi':>11s}",
            ]
            for k in range(0, K + 1, every):
                gm = f"{g['mean_X2'][k]:>12.6g}  {g['se_X2'][k]:>9.3g}" if g else f"{'—':>23s}"
                lines.append(
                    f"{k:>4d}  {gm}  {p['mean_X2'][k]:>12.6g}  {p['se_X2'][k]:>9.3g}  "
                    f"{run['exact_X2_lo'][k]:>11.6g}  {run['exact_X2_hi'][k]:>11.6g}"
                )
            at = run["plain_outside_at"]
            lines.append(f"exact bracket: plain Monte Carlo {_where(at, K)}")
            if g is not None:
                lines.append(
                    f"exact bracket: guided estimate {_where(run['guided_outside_at'], K)}; "
                    "its E||d(k)||^2 is within "
                    f"{run['guided_max_abs_z']:.2f} s.e. of the exact value at every k"
                )
            for w in p["warnings"] + (g["warnings"] if g else []):
                if not w.startswith("estimator:"):  # which estimator ran: the table says so
                    lines.append(f"warning (tau={run['tau']:g}): {w}")
        return "\n".join(lines)


def demo(
    out: str | os.PathLike,
    *,
    paths: int = 1_000_000,
    guided_paths: int = 100_000,
    steps: int = 50,
    seed: int = 0,
    keep: int = 20,
    log: Callable[[str], None] | None = None,
) -> Demo:
    """The Section 6.1 experiment alone, at chosen sizes: `jaxcons demo`.

    **Arguments:**

    - `out`: output folder (created if needed, only after the arguments are checked; removed
      again if the run fails and it was created by this call).
    - `paths`: plain Monte Carlo paths (the paper: 10^6). `guided_paths`: guided estimator paths.
    - `steps`: steps `K`. `seed`: the seed (tau = 1 uses `seed`, tau = 1.14 `seed + 1`).
    - `keep`: single trajectories drawn in the figure (at most 1024).
    - `log`: called with one line of progress per run (`None`: silent).

    **Returns:** a `Demo` (its `table()` is what `jaxcons demo` prints).

    **Raises:** `InputError` naming the argument for a bad size or an `out` that is a file.
    """

    paths = check_int("paths", paths, 1, 2**31)
    guided_paths = check_int("guided_paths", guided_paths, 1, 2**31)
    steps = check_int("steps", steps, 1, 100_000)
    keep = check_int("keep", keep, 0, min(1024, paths))
    seed = check_int("seed", seed, 0, 2**64 - 2)  # the second run uses seed + 1
    out = os.fspath(out)
    created = prepare_folder(out)  # a file, a read-only folder or file system: refused now
    written: list[str] = []
    try:
        import jax

        results: list = []
        with jax.enable_x64(True):
            data = _compute(
                paths=paths,
                guided_paths=guided_paths,
                steps=steps,
                seed=seed,
                keep=keep,
                log=log,
                results=results,
            )
        for res in results:
            tau = float(res.metadata["schedule"]["tau"][0])
            tail = "_plain" if api.has_guided() and res.estimator == "plain" else ""
            path = os.path.join(out, f"demo_tau{tau:g}{tail}.json")
            write_json(path, res.to_dict())
            written.append(path)
        png = os.path.join(out, "demo.png")
        draw(data, png)
        written.append(png)
    except BaseException:
        for p in written:
            if os.path.exists(p):
                os.remove(p)
        if created and os.path.isdir(out) and not os.listdir(out):
            os.rmdir(out)
        raise
    return Demo(data, png, written[:-1])
