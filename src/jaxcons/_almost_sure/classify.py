"""The paper's summary table made executable: which regimes hold for a model and a `tau`.

Six statements, each with a verdict and the numbers behind it:

- **mean-square consensus**: `rho(T_tau) < 1` (iff `tau < tau_dagger`, strictly: see
  docs/theory/errata.md), or `tau < 1/max indeg` (Lemma 1) where `rho` is unavailable.
- **mean-square divergence**: `rho(T_tau) > 1`.
- **a.s. consensus (certified, tau < tau_dagger)**: `rho(T_tau) < 1` (Theorems 3(i)/6(i) of the
  LaTeX numbering; their proof needs `rho < 1`), or Lemma 1's `tau < 1/max indeg`.
- **a.s. consensus (Lyapunov estimate)**: the interval `lambda +- z se` lies below 0, or
  `lambda = -inf` (exact finite-time consensus).
- **a.s. divergence (certified, tau > tau_natural)**: `tau > tau_natural` (Theorem 5; Theorem 7
  for the Markov model on complete graphs).
- **a.s. divergence (Lyapunov estimate)**: the interval `lambda +- z se` lies above 0.

A verdict is `True` (holds), `False` (does not hold / no certificate applies) or `None`
(inconclusive: the interval contains 0; not applicable; or not computed).

The verdicts come from one declarative table, `RULES`: for each regime, in table order, a list
of `(condition, holds, status, text, numbers)` rows; the first row whose condition holds on the
facts (`rho`, `tau_dagger`, the bounds, the Lyapunov interval) gives the verdict.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp

from .._errors import GraphError, InputError
from .._graph import require_spanning_tree
from .._results import AbstractResult
from .._schedule import Schedule
from .bounds import tau_indegree, tau_natural
from .lyapunov import Z95, lyapunov_exponent
from .threshold import radius_result_or_none, tau_dagger_bracket_or_none

#: `|rho - 1|` up to this is float64 rounding of the eigenvalue near 1.
_ROUNDING = 1e-13
#: The paper's consensus theorems and the documentation pages behind the texts below.
_EQ_DOC = "docs/theory/errata.md"
_SHARP_DOC = "docs/theory/almost-sure.md"

MS_CONSENSUS = "mean-square consensus"
MS_DIVERGENCE = "mean-square divergence"
AS_CONSENSUS_CERT = "a.s. consensus (certified, tau < tau_dagger)"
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


class Verdict(AbstractResult):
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


class Classification(AbstractResult):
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
            # the shortest text that reads back as the value: near a threshold the verdict can
            # turn on digits that a fixed precision would round away (1.999998 is not 2)
            f"tau = {float(self.tau)!r}"
            + (f" (step size s = {float(self.step_size)!r})" if self.step_size != self.tau else ""),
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

    def columns(self) -> dict[str, list]:
        """One row per regime (`regime`, `holds`, `status`, `how`), in the order of
        `REGIMES`."""
        keys = ("regime", "holds", "status", "how")
        return {k: [getattr(v, k) for v in self.verdicts] for k in keys}


def _verdict(regime, holds, status, how, **numbers) -> Verdict:
    return Verdict(regime, holds, status, how, dict(numbers))


def _step_size(tau) -> tuple[float, float]:
    if isinstance(tau, Schedule):
        if tau.period != 1:
            raise InputError(
                "tau: classify needs a uniform sampling interval (assumption A3), got a "
                f"periodic schedule of period {tau.period}"
            )
        return float(tau.taus[0]), float(tau.effective()[0])
    if isinstance(tau, bool) or not isinstance(tau, (int, float)):
        raise InputError(f"tau must be a positive number or a uniform Schedule, got {tau!r}")
    tau = float(tau)
    if not (math.isfinite(tau) and tau > 0):
        raise InputError(f"tau (sampling interval) must lie in (0, inf), got {tau:g}")
    return tau, tau


# ------------------------------------------------------------------------ the Lyapunov sign
def lyapunov_sign(result, z: float = Z95) -> int:
    """`-1` if the interval `lambda +- z se` lies below 0 (or `lambda = -inf`), `+1` if above,
    `0` if it contains 0 (inconclusive)."""
    lo, hi = result.ci(z)
    return -1 if hi < 0 else 1 if lo > 0 else 0


def almost_sure_verdict(result, z: float = Z95) -> str:
    """The almost-sure verdict of a Lyapunov estimate, in words (as in `classify`).

    **Arguments:**

    - `result`: a `LyapunovResult` (from `lyapunov_exponent`).
    - `z`: the normal quantile of the interval `lambda +- z se` (default 1.96).

    **Returns:** `"a.s. consensus"` (the interval lies below 0, or `lambda = -inf`),
    `"a.s. divergence"` (above 0) or `"inconclusive (the interval contains 0)"`.

    >>> import jaxcons as jc
    >>> r = jc.lyapunov_exponent(jc.IIDModel(jc.paper4(), 0.5), 0.4, paths=64, steps=200)
    >>> jc.almost_sure_verdict(r)
    'a.s. consensus'
    """
    return {
        -1: "a.s. consensus",
        1: "a.s. divergence",
        0: "inconclusive (the interval contains 0)",
    }[lyapunov_sign(result, z)]


# ------------------------------------------------------------------------------ the facts
class _Facts(NamedTuple):
    """Everything a verdict is decided on, computed once."""

    s: float  # the step size
    n: int
    rho: float | None
    rho_rounding: float  # how far from 1 rho must be for its side of 1 to be certain
    rho_note: str
    td: float | None
    td_note: str  # why `td` is None ("" when it is not)
    bracket: tuple[float, float] | None  # the solver's bracket of tau_dagger
    ind: float  # 1 / max indeg
    nat: float | None  # tau_natural (None: not applicable)
    nat_note: str
    nat_sharp: float | None
    nat_a: float | None
    nat_reason: str
    lyap: object | None  # LyapunovResult
    sign: int | None  # lyapunov_sign, None when not computed
    lyap_txt: str
    lyap_num: dict

    @property
    def tdtxt(self) -> str:
        return f", tau_dagger = {self.td:.6g}" if self.td is not None else ""

    @property
    def below_indeg(self) -> bool:
        return self.s < self.ind

    @property
    def has_rho(self) -> bool:
        return self.rho is not None

    @property
    def in_bracket(self) -> bool:
        """`s` lies strictly inside the bracket of `tau_dagger` (`rho(lo) < 1 <= rho(hi)`), or
        `rho` is 1 to rounding at `s = tau_dagger`: which side `s` is on is not decided."""
        if not self.has_rho or self.bracket is None:
            return False
        lo, hi = self.bracket
        if lo < self.s < hi:
            return True
        return abs(self.rho - 1.0) <= self.rho_rounding and abs(self.s - self.td) <= 1e-9 * self.td

    @property
    def rho_is_rounding(self) -> bool:
        """`rho` is within its rounding of 1 (tiny `q`: `rho = 1 - O(q)`; or an edge's `q` or
        weight close to 0, which makes the eigenvalue badly conditioned) while `tau` is clearly
        away from `tau_dagger`: then the side of `tau_dagger` decides (Theorems 2, 3)."""
        return (
            self.has_rho
            and self.td is not None
            and not self.in_bracket
            and abs(self.rho - 1.0) <= self.rho_rounding
            and abs(self.s - self.td) > 1e-9 * self.td
        )

    @property
    def rho_unresolved(self) -> bool:
        """`rho` is within its rounding of 1 and no `tau_dagger` decides the side (its root find
        failed, typically for the same reason: an edge probability so small that
        `rho(T_tau) - 1` is rounding noise at every tau): nothing is decided."""
        return self.has_rho and self.td is None and abs(self.rho - 1.0) <= self.rho_rounding

    def numbers(self, keys) -> dict:
        table = {
            "rho": self.rho,
            "tau_dagger": self.td,
            "tau_dagger_bracket": None if self.bracket is None else list(self.bracket),
            "tau_indegree": self.ind,
            "tau_natural": self.nat,
            "reason": self.nat_reason,
        }
        if keys == "lyapunov":
            return dict(self.lyap_num)
        return {k: table[k] for k in keys}


class Rule(NamedTuple):
    """One row of `RULES`: when `condition(facts)` holds, the regime gets this verdict."""

    condition: Callable[[_Facts], bool]
    holds: bool | None
    status: str
    text: Callable[[_Facts], str]
    numbers: tuple | str = ()


def _always(f: _Facts) -> bool:
    return True


def _fmt_rho(rho: float) -> str:
    """`rho` with as many digits as it takes to tell it from 1 (`0.9999999998`, not `1`)."""
    for digits in (6, 9, 12, 15, 17):
        text = f"{rho:.{digits}g}"
        if float(text) != 1.0 or rho == 1.0:
            return text
    return repr(rho)


def _rho_lt(f):
    return f"rho(T_tau) = {_fmt_rho(f.rho)} < 1{f.tdtxt}"


def _rho_gt(f):
    return f"rho(T_tau) = {_fmt_rho(f.rho)} > 1{f.tdtxt}"


def _undecided(f):
    lo, hi = f.bracket
    return (
        f"tau = {f.s:.17g} lies in the bracket [{lo:.17g}, {hi:.17g}] of tau_dagger = "
        f"{f.td:.17g} (rho(T_tau) = {_fmt_rho(f.rho)}): which side of the threshold it is on "
        f"is not decided (at tau = tau_dagger mean-square consensus fails, see {_EQ_DOC})"
    )


def _rho_eq(f):
    return f"rho(T_tau) = 1: at tau = tau_dagger E||d||^2 does not tend to 0 (see {_EQ_DOC})"


def _by_threshold(f):
    side = "<" if f.s < f.td else ">"
    return (
        f"rho(T_tau) = {f.rho:.17g} is 1 to its rounding ({f.rho_rounding:.2g}); "
        f"tau = {f.s:g} {side} tau_dagger = {f.td:.6g} decides"
    )


def _unresolved(f):
    return (
        f"rho(T_tau) = {f.rho:.17g} is 1 to its rounding ({f.rho_rounding:.2g}), so its side of 1 "
        f"is not decided, and no threshold decides it ({f.td_note})"
    )


def _indeg_ms(f):
    return f"tau = {f.s:g} < 1/max indeg = {f.ind:g} (Lemma 1); rho not computed: {f.rho_note}"


def _indeg_as(f):
    rho = f"; rho = {_fmt_rho(f.rho)}" if f.rho is not None else ""
    return f"tau = {f.s:g} < 1/max indeg = {f.ind:g} (Lemma 1, Theorems 1/4){rho}"


def _not_certified_as(f):
    return f"rho(T_tau) = {_fmt_rho(f.rho)} >= 1{f.tdtxt} and tau >= 1/max indeg = {f.ind:g}"


def _why_not_natural(f):
    if math.isinf(f.nat_sharp):
        return (
            f"tau_natural = inf: tau_sharp = inf for N = {f.n} >= 3 (no tau satisfies "
            f"s(tau) >= 0, see {_SHARP_DOC}), so the theorem certifies nothing"
        )
    if math.isinf(f.nat):
        return f"tau_natural = inf: tau_flat = inf ({f.nat_a:g} = a)"
    return f"tau = {f.s:g} <= tau_natural = {f.nat:.6g}"


def _lyap_inconclusive(f):
    return f.lyap_txt + ": the interval contains 0 (tau is near tau_as); more paths/steps narrow it"


_RHO = ("rho", "tau_dagger")
_BRACKET = ("rho", "tau_dagger", "tau_dagger_bracket")
_NOT_COMPUTED_LYAP = Rule(
    lambda f: f.lyap is None, None, "not computed", lambda f: "no Lyapunov estimate asked for"
)

#: The regime table: for each regime (in table order), its rules, first match wins.
RULES: dict[str, tuple[Rule, ...]] = {
    MS_CONSENSUS: (
        Rule(lambda f: f.in_bracket, None, "inconclusive", _undecided, _BRACKET),
        Rule(lambda f: f.rho_unresolved, None, "inconclusive", _unresolved, _RHO),
        Rule(lambda f: f.rho_is_rounding and f.s < f.td, True, "holds", _by_threshold, _RHO),
        Rule(lambda f: f.rho_is_rounding, False, "does not hold", _by_threshold, _RHO),
        Rule(lambda f: f.has_rho and f.rho < 1, True, "holds", _rho_lt, _RHO),
        Rule(lambda f: f.has_rho and f.rho > 1, False, "does not hold", _rho_gt, _RHO),
        Rule(lambda f: f.has_rho, False, "does not hold", _rho_eq, _RHO),
        Rule(lambda f: f.below_indeg, True, "holds", _indeg_ms, ("tau_indegree",)),
        Rule(_always, None, "not computed", lambda f: f.rho_note),
    ),
    MS_DIVERGENCE: (
        Rule(lambda f: f.in_bracket, None, "inconclusive", _undecided, _BRACKET),
        Rule(lambda f: f.rho_unresolved, None, "inconclusive", _unresolved, _RHO),
        Rule(
            lambda f: f.rho_is_rounding and f.s < f.td, False, "does not hold", _by_threshold, _RHO
        ),
        Rule(lambda f: f.rho_is_rounding, True, "holds", _by_threshold, _RHO),
        Rule(lambda f: f.has_rho and f.rho < 1, False, "does not hold", _rho_lt, _RHO),
        Rule(lambda f: f.has_rho and f.rho > 1, True, "holds", _rho_gt, _RHO),
        Rule(lambda f: f.has_rho, None, "inconclusive", _rho_eq, _RHO),
        Rule(lambda f: f.below_indeg, False, "does not hold", _indeg_ms, ("tau_indegree",)),
        Rule(_always, None, "not computed", lambda f: f.rho_note),
    ),
    AS_CONSENSUS_CERT: (
        Rule(
            lambda f: f.below_indeg,
            True,
            "holds",
            _indeg_as,
            ("tau_indegree", "rho", "tau_dagger"),
        ),
        Rule(
            lambda f: f.in_bracket,
            None,
            "inconclusive",
            lambda f: f"{_undecided(f)}; tau >= 1/max indeg = {f.ind:g}",
            ("tau_indegree", *_BRACKET),
        ),
        Rule(
            lambda f: f.rho_is_rounding and f.s < f.td,
            True,
            "holds",
            lambda f: f"{_by_threshold(f)} (Theorem 3(i) / 6(i))",
            ("rho", "tau_dagger", "tau_indegree"),
        ),
        Rule(
            lambda f: f.has_rho and f.rho < 1 and not (f.rho_is_rounding or f.rho_unresolved),
            True,
            "holds",
            lambda f: f"{_rho_lt(f)} (Theorem 3(i) / 6(i))",
            ("rho", "tau_dagger", "tau_indegree"),
        ),
        Rule(
            lambda f: f.rho_unresolved,
            False,
            "not certified",
            lambda f: f"{_unresolved(f)}; tau >= 1/max indeg = {f.ind:g}",
            ("rho", "tau_dagger", "tau_indegree"),
        ),
        Rule(
            lambda f: f.has_rho,
            False,
            "not certified",
            _not_certified_as,
            ("rho", "tau_dagger", "tau_indegree"),
        ),
        Rule(
            _always,
            None,
            "not computed",
            lambda f: f"tau >= 1/max indeg = {f.ind:g}; {f.rho_note}",
            ("tau_indegree",),
        ),
    ),
    AS_CONSENSUS_LYAP: (
        _NOT_COMPUTED_LYAP,
        Rule(lambda f: f.sign < 0, True, "holds", lambda f: f.lyap_txt, "lyapunov"),
        Rule(lambda f: f.sign > 0, False, "does not hold", lambda f: f.lyap_txt, "lyapunov"),
        Rule(_always, None, "inconclusive", _lyap_inconclusive, "lyapunov"),
    ),
    AS_DIVERGENCE_CERT: (
        Rule(lambda f: f.nat is None, None, "not applicable", lambda f: f.nat_note),
        Rule(
            lambda f: f.s > f.nat,
            True,
            "holds",
            lambda f: f"tau = {f.s:g} > tau_natural = {f.nat:.6g}",
            ("tau_natural",),
        ),
        Rule(_always, False, "not certified", _why_not_natural, ("tau_natural", "reason")),
    ),
    AS_DIVERGENCE_LYAP: (
        _NOT_COMPUTED_LYAP,
        Rule(lambda f: f.sign < 0, False, "does not hold", lambda f: f.lyap_txt, "lyapunov"),
        Rule(lambda f: f.sign > 0, True, "holds", lambda f: f.lyap_txt, "lyapunov"),
        Rule(_always, None, "inconclusive", _lyap_inconclusive, "lyapunov"),
    ),
}
assert tuple(RULES) == REGIMES


def _decide(regime: str, facts: _Facts) -> Verdict:
    for rule in RULES[regime]:
        if rule.condition(facts):
            return _verdict(
                regime, rule.holds, rule.status, rule.text(facts), **facts.numbers(rule.numbers)
            )
    raise AssertionError(f"no rule of {regime!r} applies")  # pragma: no cover: last is _always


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
    require_spanning_tree(g, "classify (the certified regimes)")
    if not (isinstance(z, (int, float)) and math.isfinite(z) and z > 0):
        raise InputError(f"z must be a finite number > 0, got {z!r}")
    ind = tau_indegree(model)
    try:
        nat = tau_natural(model)
        nat_note = ""
    except GraphError as exc:  # Theorem 7 off complete graphs
        nat, nat_note = None, str(exc)
    radius, rho_note = radius_result_or_none(model, s)
    rho = None if radius is None else float(radius.rho)
    td, bracket, td_note = (
        tau_dagger_bracket_or_none(model) if rho is not None else (None, None, "")
    )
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
    lyap_num, txt, sign = {}, "", None
    if lyap is not None:
        lo, hi = lyap.ci(z)
        sign = lyapunov_sign(lyap, z)
        lyap_num = dict(
            lyapunov=lyap.lyapunov,
            se=lyap.se,
            ci=[lo, hi],
            frac_exact_consensus=lyap.frac_exact_consensus,
            paths=lyap.paths,
            steps=lyap.steps,
            warnings=list(lyap.warnings),
        )
        if math.isinf(lyap.lyapunov):
            txt = (
                f"lambda = -inf: {lyap.frac_exact_consensus:.1%} of paths reached exact "
                f"consensus by step {lyap.consensus_step_max}"
            )
        else:
            txt = f"lambda = {lyap.lyapunov:.5g} +- {z * lyap.se:.2g} ({z:.3g} se)"
    facts = _Facts(
        s=s,
        n=g.n,
        rho=rho,
        rho_rounding=_ROUNDING if radius is None else max(_ROUNDING, float(radius.rounding)),
        rho_note=rho_note,
        td=td,
        td_note=td_note,
        bracket=bracket,
        ind=ind.value,
        nat=None if nat is None else nat.value,
        nat_note=nat_note,
        nat_sharp=None if nat is None else nat.details["tau_sharp"],
        nat_a=None if nat is None else nat.details["a"],
        nat_reason="" if nat is None else nat.reason,
        lyap=lyap,
        sign=sign,
        lyap_txt=txt,
        lyap_num=lyap_num,
    )
    out = [_decide(regime, facts) for regime in REGIMES]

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
        "tau_dagger_bracket": None if bracket is None else list(bracket),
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
    elif by[AS_CONSENSUS_CERT].status == "inconclusive" and by[AS_CONSENSUS_LYAP].holds is None:
        asv = "almost sure: not decided (tau is within the bracket of tau_dagger)"
    elif by[AS_CONSENSUS_LYAP].status == "inconclusive":
        asv = "almost sure: inconclusive (tau is within the error of tau_as)"
    else:
        asv = "almost sure: not determined"
    out = f"{ms}; {asv}"
    if by[MS_DIVERGENCE].holds and (by[AS_CONSENSUS_LYAP].holds or by[AS_CONSENSUS_CERT].holds):
        out += " (tau_dagger < tau < tau_as: E X^2 diverges while almost every path converges)"
    return out
