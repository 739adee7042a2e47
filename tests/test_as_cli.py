"""`jaxcons lyapunov`, `bounds`, `classify`, `threshold --grad`: numbers and one-line errors."""

from __future__ import annotations

import json
import math

import pytest

import jaxcons as jc
from jaxcons._cli import main

SMALL = ["--paths", "256", "--steps", "400", "--burn-in", "400"]  # as in the library tests


def run_json(capsys, argv):
    assert main(argv + ["--json", "-"]) == 0
    out = capsys.readouterr().out
    return json.loads(out)


def as_float(v):
    return float(v) if isinstance(v, str) else v  # "inf" / "-inf" from write_json


def test_lyapunov_single_scan_and_threshold(capsys):
    d = run_json(
        capsys,
        ["lyapunov", "--graph", "paper4", "--model", "iid", "--q", "0.5", "--tau", "1.5", *SMALL],
    )
    api = jc.lyapunov_exponent(
        jc.IIDModel(jc.paper4(), 0.5), 1.5, paths=256, steps=400, burn_in=400
    )
    assert d["lyapunov"] == pytest.approx(api.lyapunov, rel=1e-12)
    assert d["se"] == pytest.approx(api.se, rel=1e-12)
    assert d["frac_exact_consensus"] == 0.0
    d = run_json(capsys, ["lyapunov", "--tau", "1.0", *SMALL])
    assert as_float(d["lyapunov"]) == -math.inf and d["frac_exact_consensus"] == 1.0
    d = run_json(capsys, ["lyapunov", "--scan", "1.0:2.0:3", *SMALL])
    assert d["tau"] == [1.0, 1.5, 2.0] and len(d["lyapunov"]) == 3 and len(d["se"]) == 3
    assert as_float(d["lyapunov"][0]) == -math.inf and d["lyapunov"][1] < d["lyapunov"][2]
    d = run_json(
        capsys, ["lyapunov", "--find-threshold", "--range", "1.1:1.9", "--grid", "3", *SMALL]
    )
    # The command is the library call: same seed, same numbers.
    model = jc.IIDModel(jc.paper4(), 0.5)
    lib = jc.tau_as(model, tau_range=(1.1, 1.9), grid=3, paths=256, steps=400, burn_in=400)
    assert d["tau_as"] == pytest.approx(lib.tau_as, rel=1e-12)
    assert (d["tau_as_lo"], d["tau_as_hi"]) == pytest.approx((lib.tau_as_lo, lib.tau_as_hi))
    # Independent truths: mean-square consensus implies a.s. consensus (tau_dagger <= tau_as),
    # and the CLI's own single-tau estimates change sign across its interval.
    assert d["tau_as_hi"] > jc.tau_dagger(model).tau
    below = run_json(capsys, ["lyapunov", "--tau", f"{d['tau_as_lo'] - 0.05:.6f}", *SMALL])
    above = run_json(capsys, ["lyapunov", "--tau", f"{d['tau_as_hi'] + 0.05:.6f}", *SMALL])
    assert as_float(below["lyapunov"]) < 0 < as_float(above["lyapunov"])
    # The text output names the numbers and the library's verdict.
    assert main(["lyapunov", "--tau", "1.5", *SMALL]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"lambda = {api.lyapunov:.6g}")
    assert lines[1].startswith(jc.almost_sure_verdict(api) + ";")


def test_bounds_json(capsys):
    d = run_json(capsys, ["bounds", "--graph", "paper4", "--model", "iid", "--q", "0.5"])
    assert d["tau_lemma1"] == pytest.approx(1 / 3)
    assert d["tau_indegree"] == 0.5
    assert as_float(d["tau_sharp"]) == math.inf and as_float(d["tau_natural"]) == math.inf
    assert d["tau_flat"] == 1 + 3 * 8**7
    d = run_json(
        capsys, ["bounds", "--graph", "complete:2", "--model", "markov", "--p", "0.6", "--q", "0.9"]
    )
    assert d["tau_sharp"] == 2.0
    assert d["tau_natural"] == pytest.approx(max(2.0, 1 + 4**1.5), rel=1e-6)
    assert main(["bounds", "--graph", "paper4"]) == 0
    assert "tau_natural" in capsys.readouterr().out


def test_classify_table_and_json(capsys):
    assert main(["classify", "--graph", "paper4", "--q", "0.5", "--tau", "1.2", *SMALL]) == 0
    out = capsys.readouterr().out
    for regime in jc.REGIMES:
        assert regime in out
    d = run_json(capsys, ["classify", "--tau", "1.2", *SMALL])
    assert d["regimes"]["mean-square divergence"] is True
    assert d["regimes"]["a.s. consensus (Lyapunov estimate)"] is True


@pytest.mark.parametrize(
    "argv,msg",
    [
        (["lyapunov", "--tau", "-1"], "tau (sampling interval) must lie in (0, inf)"),
        (["lyapunov", "--q", "1.5"], "q must lie in (0, 1]"),
        (["lyapunov", "--scan", "1:2"], "--scan must be LO:HI:N"),
        (["lyapunov", "--range", "1:2"], "--range is only for --find-threshold"),
        (["lyapunov", "--paths", "1"], "paths must be an integer in [2,"),
        (
            [
                "bounds",
                "--graph",
                "cycle:3",
                "--model",
                "markov",
                "--p",
                "0.5",
                "--q",
                "0.5",
                "--method",
                "enumerate",
            ],
            None,
        ),
        (["classify", "--tau", "0"], "must lie in (0, inf)"),
    ],
)
def test_cli_errors_are_one_line(capsys, argv, msg):
    rc = main(argv)
    captured = capsys.readouterr()
    err, out = captured.err, captured.out
    if msg is None:  # valid input: tau_natural not applicable is reported, not an error
        assert rc == 0 and err == ""
        rows = {line.split()[0]: line for line in out.splitlines() if line and line[0] != " "}
        assert rows["tau_lemma1"].split()[1] == "0.5"  # 1/(N-1) for N = 3
        assert rows["tau_indegree"].split()[1] == "1"  # 1/max indeg on a cycle
        assert rows["tau_natural"].split()[1] == "n/a" and "complete graphs only" in out
        return
    assert rc == 2
    assert msg in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_bounds_without_spanning_tree(tmp_path, capsys):
    f = tmp_path / "two_pieces.csv"
    f.write_text("src,dst\n0,1\n2,3\n")
    assert main(["bounds", "--graph", str(f)]) == 2
    err = capsys.readouterr().err
    assert "directed spanning tree" in err and "[2, 3]" in err


def test_threshold_grad_on_a_graph_past_the_dense_solver(capsys):
    """`--grad` on cycle:12 (N >= 10: the radius leaves the dense method). Two independent
    truths: Euler's relation for the weights (tau(c a) = tau(a) / c, so sum_e a_e d tau/d a_e =
    -tau) and a central finite difference in q."""
    base = ["threshold", "--graph", "cycle:12", "--q", "0.75"]
    d = run_json(capsys, base + ["--grad"])
    tau = d["tau_dagger"]
    assert d["grad_of"] == "tau_dagger" and set(d["grad"]) == {"q", "weights"}
    assert d["grad"]["weights"] == pytest.approx(-tau, rel=1e-8)
    h = 1e-5
    hi = run_json(capsys, ["threshold", "--graph", "cycle:12", "--q", f"{0.75 + h!r}"])
    lo = run_json(capsys, ["threshold", "--graph", "cycle:12", "--q", f"{0.75 - h!r}"])
    fd = (hi["tau_dagger"] - lo["tau_dagger"]) / (2 * h)
    assert d["grad"]["q"] == pytest.approx(fd, rel=1e-5)


def test_progress_spinner_writes_to_stderr_only(capsys):
    import time

    from jaxcons._cli._messages import busy

    with busy("threshold", True):
        time.sleep(0.7)
    cap = capsys.readouterr()
    assert cap.out == "" and "threshold" in cap.err
    with busy("threshold", False):
        pass
    assert capsys.readouterr().err == ""


def test_lyapunov_scan_and_threshold_honour_the_variant(capsys):
    # --scan ... --variant exp is the library's exp scan (the plain scan at s = 1 - exp(-tau)),
    # not the plain scan at tau
    d = run_json(capsys, ["lyapunov", "--scan", "1.0:2.0:3", "--variant", "exp", *SMALL])
    m = jc.IIDModel(jc.paper4(), 0.5)
    lib = jc.lyapunov_scan(m, [1.0, 1.5, 2.0], variant="exp", paths=256, steps=400, burn_in=400)
    assert d["variant"] == "exp" and d["lyapunov"] == lib.lyapunov.tolist()
    assert all(v < 0 for v in d["lyapunov"])  # s < 1 < tau_dagger here: consensus
    # --find-threshold --variant exp: no boundary, said in words, no number printed
    assert main(["lyapunov", "--find-threshold", "--variant", "exp", *SMALL]) == 0
    out = capsys.readouterr().out
    assert out.startswith("tau_as = inf:") and "no almost-sure boundary" in out
    d = run_json(capsys, ["lyapunov", "--find-threshold", "--variant", "exp", *SMALL])
    assert d["tau_as"] == "inf" and d["variant"] == "exp" and d["note"]


def test_bounds_cli_rescales_tau_flat_with_the_weights(capsys):
    d = run_json(capsys, ["bounds", "--graph", "complete:2", "--weights", "0.01,0.01"])
    assert d["tau_flat"] == pytest.approx(6500.0, rel=1e-12)
    assert d["tau_natural"] == pytest.approx(6500.0, rel=1e-12)
    d = run_json(
        capsys,
        ["bounds", "--graph", "complete:2", "--weights", "0.01,0.01", "--model", "markov",
         "--p", "0.6", "--q", "0.9"],
    )  # fmt: skip
    assert d["tau_flat"] == pytest.approx((1 + 4**1.5) / 0.01, rel=1e-12)


def test_classify_cli_at_tau_dagger_is_undecided(capsys):
    td = jc.tau_dagger(jc.IIDModel(jc.paper4(), 0.5)).tau
    d = run_json(capsys, ["classify", "--tau", repr(td), "--no-lyapunov"])
    for regime in jc.REGIMES[:3]:
        assert d["regimes"][regime] is None
    assert main(["classify", "--tau", repr(td), "--no-lyapunov"]) == 0
    assert "1 < 1" not in capsys.readouterr().out


def test_long_lyapunov_work_is_announced_before_it_starts(capsys, monkeypatch):
    # the note comes from the arguments alone (paths x (burn-in + steps) x tau values x edges),
    # before the work: a threshold at 1e3 edge updates makes the small run "long"
    from jaxcons._cli import lyapunov as cli

    assert main(["lyapunov", "--tau", "1.5", *SMALL]) == 0
    assert "note:" not in capsys.readouterr().err  # 256 x 800 x 4 = 8e5 edge updates: quiet
    monkeypatch.setattr(cli, "LONG_WORK", 1e3)
    for argv in (["--tau", "1.5"], ["--scan", "1:2:3"], ["--find-threshold", "--grid", "3"]):
        assert main(["lyapunov", *argv, *SMALL]) == 0
        err = capsys.readouterr().err
        work = 256 * 800 * 4 * (3 if "--scan" in argv or "--grid" in argv else 1)
        work *= 3 if "--find-threshold" in argv else 1
        assert f"{float(work):.2g} edge updates" in err and "fewer --paths" in err, err
    assert main(["lyapunov", "--tau", "1.5", *SMALL, "--quiet"]) == 0
    assert "note:" not in capsys.readouterr().err


def test_lyapunov_and_classify_print_the_estimate_warnings(capsys):
    argv = ["--tau", "1.2", "--paths", "64", "--steps", "50", "--burn-in", "0"]
    assert main(["lyapunov", *argv]) == 0
    assert "warning: a burn-in of 0 steps (below 100)" in capsys.readouterr().err
    assert main(["classify", *argv]) == 0
    assert "warning: a burn-in of 0 steps (below 100)" in capsys.readouterr().err
    d = run_json(capsys, ["lyapunov", *argv])
    assert d["warnings"] and "transient" in d["warnings"][0]
