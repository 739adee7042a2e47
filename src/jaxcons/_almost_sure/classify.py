"""The paper's summary table made executable: which regimes hold for a model and a `tau`.

Six statements, each with a verdict and the numbers behind it:

- **mean-square consensus**: `rho(T_tau) < 1` (MATH.md: iff `tau < tau_dagger`, strictly), or
  `tau < 1/max indeg` (Lemma 1) where `rho` is unavailable.
- **mean-square divergence**: `rho(T_tau) > 1`.
- **a.s. consensus (certified, tau <= tau_dagger)**: `rho(T_tau) < 1` (Theorems 3(i)/6(i) of the
  LaTeX numbering; their proof needs `rho < 1`), or Lemma 1's `tau < 1/max indeg`.
- **a.s. consensus (Lyapunov estimate)**: the interval `lambda +- z se` lies below 0, or
  `lambda = -inf` (exact finite-time consensus).
- **a.s. divergence (certified, tau > tau_natural)**: `tau > tau_natural` (Theorem 5; Theorem 7
  for the Markov model on complete graphs).
- **a.s. divergence (Lyapunov estimate)**: the interval `lambda +- z se` lies above 0.

A verdict is `True` (holds), `False` (does not hold / no certificate applies) or `None`
(inconclusive: the interval contains 0; not applicable; or not computed).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp

from .._errors import GraphError, InputError
from .._schedule import Schedule
from .bounds import tau_indegree, tau_natural
from .lyapunov import Z95, lyapunov_exponent
from .threshold import spectral_radius_or_none, tau_dagger_or_none

MS_CONSENSUS = "mean-square consensus"
MS_DIVERGENCE = "mean-square divergence"
AS_CONSENSUS_CERT = "a.s. consensus (certified, tau <= tau_dagger)"
AS_CONSENSUS_LYAP = "a.s. consensus (Lyapunov estimate)"
AS_DIVERGENCE_CERT = "a.s. divergence (certified, tau > tau_natural)"
AS_DIVERGENCE_LYAP = "a.s. divergence (Lyapunov estimate)"
#: The six regimes, in table order.
REGIMES = (
    MS_CONSENSUS,
    MS_DIVERGENCE,
    AS_CONSENSUS_CERT,
    AS_CONSENSUS_LYAP,
    AS_DIVERGENCE_CERT,
    AS_DIVERGENCE_LYAP,
)


class Verdict(eqx.Module):
    """One row of the table.

    **Attributes:** `regime` (one of `REGIMES`); `holds` (`True`, `False` or `None`); `status`
    (`"holds"`, `"does not hold"`, `"not certified"`, `"inconclusive"`, `"not applicable"`,
    `"not computed"`); `how` (the criterion with its numbers, in words); `numbers` (a dict).
    """

    regime: str = eqx.field(static=True)
    holds: bool | None = eqx.field(static=True)
    status: str = eqx.field(static=True)
    how: str = eqx.field(static=True)
    numbers: dict

    def to_dict(self) -> dict:
        return {
            "regime": self.regime,
            "holds": self.holds,
            "status": self.status,
            "how": self.how,
            "numbers": self.numbers,
        }


class Classification(eqx.Module):
    """The regimes at one `tau`. `verdicts` in the order of `REGIMES`; `summary` in words.

    `classification[regime]` gives the `Verdict` of a regime; `table()` the printable table.
    """

    tau: float
    step_size: float
    model: dict
    verdicts: tuple
    summary: str
    consistent: bool
    numbers: dict

    def __getitem__(self, regime: str) -> Verdict:
        for v in self.verdicts:
            if v.regime == regime:
                return v
        raise KeyError(f"no regime {regime!r}; regimes: {list(REGIMES)}")

    def table(self) -> str:
        w = max(len(r) for r in REGIMES)
        lines = [
            f"tau = {self.tau:g}"
            + (f" (step size s = {self.step_size:g})" if self.step_size != self.tau else ""),
            f"{'regime':<{w}}  {'verdict':<14}  how",
        ]
        lines.append("-" * (w + 2 + 14 + 2 + 40))
        for v in self.verdicts:
            lines.append(f"{v.regime:<{w}}  {v.status:<14}  {v.how}")
        lines.append(f"summary: {self.summary}")
        if not self.consistent:
            lines.append("WARNING: the certified and estimated verdicts disagree (see numbers)")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {
            "tau": self.tau,
            "step_size": self.step_size,
            "model": self.model,
            "verdicts": [v.to_dict() for v in self.verdicts],
            "regimes": {v.regime: v.holds for v in self.verdicts},
            "summary": self.summary,
            "consistent": self.consistent,
            "numbers": self.numbers,
        }


def _verdict(regime, holds, status, how, **numbers) -> Verdict:
    return Verdict(regime, holds, status, how, dict(numbers))


def _step_size(tau) -> tuple[float, float]:
    if isinstance(tau, Schedule):
        if tau.period != 1:
            raise InputError(
                "classify needs a uniform sampling interval (assumption A3), got a periodic "
                f"schedule of period {tau.period}"
            )
        return float(tau.taus[0]), float(tau.effective()[0])
    if isinstance(tau, bool) or not isinstance(tau, (int, float)):
        raise InputError(f"tau must be a positive number or a uniform Schedule, got {tau!r}")
    tau = float(tau)
    if not (math.isfinite(tau) and tau > 0):
        raise InputError(f"tau (sampling interval) must lie in (0, inf), got {tau:g}")
    return tau, tau


def classify(
    model,
    tau,
    *,
    lyapunov: bool = True,
    paths: int = 2000,
    steps: int = 2000,
    burn_in: int = 200,
    seed: int = 0,
    z: float = Z95,
    chunk_size: int | None = None,
    dtype=jnp.float64,
    devices=None,
) -> Classification:
    """Classify the regime of `model` at sampling interval `tau` (the paper's summary table).

    **Arguments:**

    - `model`: an `IIDModel` or `MarkovModel` satisfying (A1).
    - `tau`: a positive sampling interval or a uniform `Schedule` (Remark 1's `exp` variant is
      classified by its step size `s = 1 - exp(-tau)`).
    - `lyapunov`: estimate the Lyapunov exponent (default); `False` gives only the certified rows.
    - `paths`, `steps`, `burn_in`, `seed`, `chunk_size`, `dtype`, `devices`: for the estimate.
    - `z`: normal quantile of the interval of `lambda` (default 1.96).

    **Returns:** a `Classification` (`.verdicts`, `.summary`, `.table()`, `.to_dict()`).

    **Raises:** `SpanningTreeError` without (A1); `InputError`/`ModelError` on bad `tau` etc.

    >>> import jaxcons as jc
    >>> c = jc.classify(jc.IIDModel(jc.paper4(), 0.5), 0.4, lyapunov=False)
    >>> c[jc.REGIMES[2]].holds
    True
    """
    tau_val, s = _step_size(tau)
    g = model.graph
    g.require_spanning_tree("classify (the certified regimes)")
    if not (isinstance(z, (int, float)) and math.isfinite(z) and z > 0):
        raise InputError(f"z must be a finite number > 0, got {z!r}")
    ind = tau_indegree(model)
    try:
        nat = tau_natural(model)
        nat_note = ""
    except GraphError as exc:  # Theorem 7 off complete graphs
        nat, nat_note = None, str(exc)
    rho, rho_note = spectral_radius_or_none(model, s)
    td, _ = tau_dagger_or_none(model) if rho is not None else (None, rho_note)
    lyap = None
    if lyapunov:
        lyap = lyapunov_exponent(
            model,
            tau if isinstance(tau, Schedule) else tau_val,
            paths=paths,
            steps=steps,
            burn_in=burn_in,
            seed=seed,
            chunk_size=chunk_size,
            dtype=dtype,
            devices=devices,
        )
    below_indeg = s < ind.value
    tdtxt = f", tau_dagger = {td:.6g}" if td is not None else ""
    out = []

    # -- mean square
    if rho is not None:
        if rho < 1:
            out.append(
                _verdict(
                    MS_CONSENSUS,
                    True,
                    "holds",
                    f"rho(T_tau) = {rho:.6g} < 1{tdtxt}",
                    rho=rho,
                    tau_dagger=td,
                )
            )
            out.append(
                _verdict(
                    MS_DIVERGENCE,
                    False,
                    "does not hold",
                    f"rho(T_tau) = {rho:.6g} < 1{tdtxt}",
                    rho=rho,
                    tau_dagger=td,
                )
            )
        elif rho > 1:
            out.append(
                _verdict(
                    MS_CONSENSUS,
                    False,
                    "does not hold",
                    f"rho(T_tau) = {rho:.6g} > 1{tdtxt}",
                    rho=rho,
                    tau_dagger=td,
                )
            )
            out.append(
                _verdict(
                    MS_DIVERGENCE,
                    True,
                    "holds",
                    f"rho(T_tau) = {rho:.6g} > 1{tdtxt}",
                    rho=rho,
                    tau_dagger=td,
                )
            )
        else:
            how = "rho(T_tau) = 1: at tau = tau_dagger E||d||^2 does not tend to 0 (MATH.md)"
            out.append(_verdict(MS_CONSENSUS, False, "does not hold", how, rho=rho, tau_dagger=td))
            out.append(_verdict(MS_DIVERGENCE, None, "inconclusive", how, rho=rho, tau_dagger=td))
    elif below_indeg:
        how = f"tau = {s:g} < 1/max indeg = {ind.value:g} (Lemma 1); rho not computed: {rho_note}"
        out.append(_verdict(MS_CONSENSUS, True, "holds", how, tau_indegree=ind.value))
        out.append(_verdict(MS_DIVERGENCE, False, "does not hold", how, tau_indegree=ind.value))
    else:
        out.append(_verdict(MS_CONSENSUS, None, "not computed", rho_note))
        out.append(_verdict(MS_DIVERGENCE, None, "not computed", rho_note))

    # -- a.s. consensus, certified
    if below_indeg:
        out.append(
            _verdict(
                AS_CONSENSUS_CERT,
                True,
                "holds",
                f"tau = {s:g} < 1/max indeg = {ind.value:g} (Lemma 1, Theorems 1/4)"
                + (f"; rho = {rho:.6g}" if rho is not None else ""),
                tau_indegree=ind.value,
                rho=rho,
                tau_dagger=td,
            )
        )
    elif rho is not None and rho < 1:
        out.append(
            _verdict(
                AS_CONSENSUS_CERT,
                True,
                "holds",
                f"rho(T_tau) = {rho:.6g} < 1{tdtxt} (Theorem 3(i) / 6(i))",
                rho=rho,
                tau_dagger=td,
                tau_indegree=ind.value,
            )
        )
    elif rho is not None:
        out.append(
            _verdict(
                AS_CONSENSUS_CERT,
                False,
                "not certified",
                f"rho(T_tau) = {rho:.6g} >= 1{tdtxt} and tau >= 1/max indeg = {ind.value:g}",
                rho=rho,
                tau_dagger=td,
                tau_indegree=ind.value,
            )
        )
    else:
        out.append(
            _verdict(
                AS_CONSENSUS_CERT,
                None,
                "not computed",
                f"tau >= 1/max indeg = {ind.value:g}; {rho_note}",
                tau_indegree=ind.value,
            )
        )

    # -- a.s. consensus / divergence, Lyapunov
    lyap_num = {}
    if lyap is not None:
        lo, hi = lyap.ci(z)
        lyap_num = dict(
            lyapunov=lyap.lyapunov,
            se=lyap.se,
            ci=[lo, hi],
            frac_exact_consensus=lyap.frac_exact_consensus,
            paths=lyap.paths,
            steps=lyap.steps,
        )
        if math.isinf(lyap.lyapunov):
            txt = (
                f"lambda = -inf: {lyap.frac_exact_consensus:.1%} of paths reached exact "
                f"consensus by step {lyap.consensus_step_max}"
            )
        else:
            txt = f"lambda = {lyap.lyapunov:.5g} +- {z * lyap.se:.2g} ({z:.3g} se)"
        if hi < 0:
            out.append(_verdict(AS_CONSENSUS_LYAP, True, "holds", txt, **lyap_num))
            out.append(_verdict(AS_DIVERGENCE_LYAP, False, "does not hold", txt, **lyap_num))
        elif lo > 0:
            out.append(_verdict(AS_CONSENSUS_LYAP, False, "does not hold", txt, **lyap_num))
            out.append(_verdict(AS_DIVERGENCE_LYAP, True, "holds", txt, **lyap_num))
        else:
            txt += ": the interval contains 0 (tau is near tau_as); more paths/steps narrow it"
            out.append(_verdict(AS_CONSENSUS_LYAP, None, "inconclusive", txt, **lyap_num))
            out.append(_verdict(AS_DIVERGENCE_LYAP, None, "inconclusive", txt, **lyap_num))
    else:
        out.append(_verdict(AS_CONSENSUS_LYAP, None, "not computed", "lyapunov=False"))
        out.append(_verdict(AS_DIVERGENCE_LYAP, None, "not computed", "lyapunov=False"))

    # -- a.s. divergence, certified (inserted in table order below)
    if nat is None:
        div = _verdict(AS_DIVERGENCE_CERT, None, "not applicable", nat_note)
    elif s > nat.value:
        div = _verdict(
            AS_DIVERGENCE_CERT,
            True,
            "holds",
            f"tau = {s:g} > tau_natural = {nat.value:.6g}",
            tau_natural=nat.value,
        )
    else:
        if math.isinf(nat.details["tau_sharp"]):
            why = (
                f"tau_natural = inf: tau_sharp = inf for N = {g.n} >= 3 (no tau satisfies "
                "s(tau) >= 0, MATH.md), so the theorem certifies nothing"
            )
        elif math.isinf(nat.value):
            why = f"tau_natural = inf: tau_flat = inf ({nat.details['a']:g} = a)"
        else:
            why = f"tau = {s:g} <= tau_natural = {nat.value:.6g}"
        div = _verdict(
            AS_DIVERGENCE_CERT,
            False,
            "not certified",
            why,
            tau_natural=nat.value,
            reason=nat.reason,
        )
    out.insert(4, div)

    by = {v.regime: v for v in out}
    consistent = True
    if by[AS_CONSENSUS_CERT].holds and by[AS_DIVERGENCE_LYAP].holds:
        consistent = False
    if by[AS_DIVERGENCE_CERT].holds and by[AS_CONSENSUS_LYAP].holds:
        consistent = False
    summary = _summary(by)
    numbers = {
        "tau_indegree": ind.value,
        "rho": rho,
        "tau_dagger": td,
        "tau_natural": None if nat is None else nat.value,
        **lyap_num,
    }
    return Classification(
        tau=tau_val,
        step_size=s,
        model=model.describe(),
        verdicts=tuple(out),
        summary=summary,
        consistent=consistent,
        numbers=numbers,
    )


def _summary(by) -> str:
    ms = (
        "mean-square consensus"
        if by[MS_CONSENSUS].holds
        else "mean-square divergence"
        if by[MS_DIVERGENCE].holds
        else "mean-square: unknown"
    )
    if by[AS_CONSENSUS_CERT].holds:
        asv = "almost-sure consensus (certified)"
    elif by[AS_DIVERGENCE_CERT].holds:
        asv = "almost-sure divergence (certified)"
    elif by[AS_CONSENSUS_LYAP].holds:
        asv = "almost-sure consensus (Lyapunov estimate)"
    elif by[AS_DIVERGENCE_LYAP].holds:
        asv = "almost-sure divergence (Lyapunov estimate)"
    elif by[AS_CONSENSUS_LYAP].status == "inconclusive":
        asv = "almost sure: inconclusive (tau is within the error of tau_as)"
    else:
        asv = "almost sure: not determined"
    out = f"{ms}; {asv}"
    if by[MS_DIVERGENCE].holds and (by[AS_CONSENSUS_LYAP].holds or by[AS_CONSENSUS_CERT].holds):
        out += " (tau_dagger < tau < tau_as: E X^2 diverges while almost every path converges)"
    return out
