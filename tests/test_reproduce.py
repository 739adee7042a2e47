"""`jaxcons reproduce --size tiny` end to end, and its numbers against the analysis functions.

One run of the command line (in-process, module-scoped) writes every figure and report.md; the
tests then recompute the report's numbers with the public analysis functions and compare. Where an
independent value is known (MATH.md: tau_dagger of paper4 = 1.06886, of the 3-cycle 15/13,
Markov 3-cycle 1.0531), it is checked too, so a report that merely agreed with a wrong engine
would still fail.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import pathlib

import numpy as np
import pytest

import jaxcons as jc
from jaxcons._cli import main
from jaxcons._reproduce import EXPERIMENTS
from jaxcons._reproduce.report import _cell as cell
from jaxcons._reproduce.report import fmt

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
PRINTED: dict[str, str] = {}  # what the module's one `jaxcons reproduce` run printed


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("repro")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["reproduce", "--out", str(out), "--size", "tiny", "--quiet"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    rows = {r["key"]: r for r in report["rows"]}
    data = {m.NAME: json.loads((out / f"{m.NAME}.json").read_text()) for m in EXPERIMENTS}
    PRINTED["stdout"] = buf.getvalue()
    return out, report, rows, data


def _num(x):
    """A value from report.json (non-finite floats are written as strings)."""
    return float(x) if isinstance(x, str) else x


def test_every_figure_and_the_report_exist(run):
    out, report, rows, _ = run
    md = (out / "report.md").read_text()
    assert "| quantity | paper's value | ours | how computed |" in md
    files = {f["file"] for f in report["figures"]}
    assert files == {m.FILE for m in EXPERIMENTS}
    for f in files:
        data = (out / f).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, f
        assert f"({f})" in md  # linked from report.md
    # every row's printed value is in the Markdown table, on the row's own line
    lines = md.splitlines()
    for r in rows.values():
        quantity, ours = (cell(r[c]) for c in ("quantity", "ours"))
        line = [ln for ln in lines if ln.startswith(f"| {quantity} |")]
        assert len(line) == 1 and f"| {ours} |" in line[0], (quantity, line)
    # atomic writes leave no temporary files behind
    assert not [p.name for p in pathlib.Path(out).iterdir() if p.name.startswith(".tmp-")]


def test_printed_table(run):
    # The command prints the table: every row's quantity (cut to the column) and printed value.
    out, _, rows, _ = run
    text = PRINTED["stdout"]
    for r in rows.values():
        line = [ln for ln in text.splitlines() if ln.startswith(r["quantity"][:72])]
        assert line and line[0].rstrip().endswith(r["ours"]), r["key"]
    assert f"report: {out}/report.md" in text


def test_section61_numbers(run):
    _, _, rows, data = run
    d = data["section61"]
    model = jc.IIDModel(jc.paper4(), 0.5)
    td = jc.tau_dagger(model)
    assert rows["s61.tau_dagger"]["value"] == td.tau
    assert rows["s61.tau_dagger"]["ours"] == fmt(td.tau, 6)
    assert abs(td.tau - 1.06886) < 1e-5  # MATH.md, independent of the engine
    rho107 = jc.spectral_radius(model, 1.07).rho
    assert rows["s61.rho_at_1.07"]["value"] == rho107 and rho107 > 1.0
    for run_ in d["runs"]:
        tau = run_["tau"]
        assert rows[f"s61.rho_{tau}"]["value"] == jc.spectral_radius(model, tau).rho
        res = jc.simulate(
            model,
            tau,
            d["x0"],
            paths=d["paths"],
            steps=d["steps"],
            seed=run_["seed"],
            keep_paths=len(run_["kept_X2"][0]),
            progress=False,
        )
        K = d["steps"]
        mc = rows[f"s61.mc_X2_{tau}"]["value"]
        assert mc["mean"] == res.mean_X2[K] and mc["se"] == res.se_X2[K]
        np.testing.assert_array_equal(np.asarray(run_["mean_X2"], float), res.mean_X2)
        ex = _exact_d2(model, tau, d["x0"], K)
        br = rows[f"s61.exact_X2_{tau}"]["value"]
        np.testing.assert_allclose([br["lo"], br["hi"]], [ex[K] / 4, 2 * ex[K]], rtol=1e-12)
    # the Monte Carlo estimate at tau = 1 lies in the exact bracket, within 4 standard errors
    r1 = rows["s61.mc_X2_1.0"]["value"]
    b1 = rows["s61.exact_X2_1.0"]["value"]
    assert b1["lo"] - 4 * r1["se"] <= r1["mean"] <= b1["hi"] + 4 * r1["se"]


def _exact_d2(model, tau, x0, steps):
    return np.asarray(jc.exact_second_moments(model, tau, x0, steps=steps).d2)


def test_cycle_numbers(run):
    _, _, rows, data = run
    d = data["cycles_iid"]
    ns = d["curve"]["N"]
    for n, val in zip(ns, d["curve"]["tau_dagger"], strict=True):
        assert val == jc.tau_dagger(jc.IIDModel(jc.cycle(n), 0.6)).tau
    assert rows["c_iid.tau_dagger_N3"]["value"] == d["curve"]["tau_dagger"][0]
    assert abs(rows["c_iid.tau_dagger_N3"]["value"] - 15 / 13) < 1e-8  # MATH.md
    assert rows[f"c_iid.tau_dagger_N{ns[-1]}"]["value"] == d["curve"]["tau_dagger"][-1]
    # the paper's N = 3 intervals: the smaller converges (its caption has the order wrong)
    assert rows["c_iid.n3_rho_1.1"]["value"] < 1 < rows["c_iid.n3_rho_1.2"]["value"]

    m = data["cycles_markov"]
    for n, val in zip(m["curve"]["N"], m["curve"]["tau_dagger"], strict=True):
        assert val == jc.tau_dagger(jc.MarkovModel(jc.cycle(n), 0.6, 0.9)).tau
    assert abs(rows["c_mk.tau_dagger_N3"]["value"] - 1.0531) < 1e-4  # MATH.md
    assert rows["c_mk.n3_rho_1.0"]["value"] < 1 < rows["c_mk.n3_rho_1.1"]["value"]
    assert rows["c_mk.stationary"]["value"] == pytest.approx(0.6, abs=1e-12)


def test_almost_sure_numbers(run):
    _, _, rows, data = run
    d = data["almost_sure"]
    model = jc.IIDModel(jc.paper4(), 0.5)
    b = jc.as_bounds(model)
    assert rows["as.tau_lemma1"]["value"] == b.tau_lemma1.value
    assert rows["as.tau_indegree"]["value"] == b.tau_indegree.value
    assert _num(rows["as.tau_natural"]["value"]) == b.tau_natural.value == math.inf
    assert _num(rows["as.tau_flat"]["value"]) == b.tau_flat.value
    ly = d["lyap"]
    scan = jc.lyapunov_scan(
        model,
        d["scan"]["tau"],
        paths=ly["paths"],
        steps=ly["steps"],
        burn_in=ly["burn_in"],
        seed=d["scan"]["seed"],
    )
    np.testing.assert_array_equal([_num(v) for v in d["scan"]["lyapunov"]], scan.lyapunov)
    t = d["tau_as"]
    again = jc.tau_as(
        model,
        paths=ly["paths"],
        steps=ly["steps"],
        burn_in=ly["burn_in"],
        seed=t["seed"],
        grid=t["grid"],
        levels=t["levels"],
    )
    assert rows["as.tau_as"]["value"] == {
        "tau_as": again.tau_as,
        "lo": again.tau_as_lo,
        "hi": again.tau_as_hi,
    }
    for c in d["classification"]:
        cl = jc.classify(
            model,
            c["tau"],
            paths=ly["paths"],
            steps=ly["steps"],
            burn_in=ly["burn_in"],
            seed=d["classify_seed"],
        )
        assert rows[f"as.classify_{c['tau']:.4g}"]["ours"] == cl.summary
        assert rows[f"as.classify_{c['tau']:.4g}"]["value"] == {
            v.regime: v.holds for v in cl.verdicts
        }
    tas = rows["as.tau_as"]["value"]
    # tau_as brackets: lambda < 0 well below it and > 0 well above it, and tau_as > tau_dagger
    assert d["tau_dagger"] < tas["lo"] <= tas["tau_as"] <= tas["hi"]
    lam, se = rows["as.band_lambda"]["value"]["lyapunov"], rows["as.band_lambda"]["value"]["se"]
    assert lam + 3 * se < 0 and rows["as.band_rho"]["value"] > 1


def test_design_numbers(run):
    _, _, rows, data = run
    d = data["design"]
    g = jc.paper4()
    q = np.asarray(d["q_designed"], float)
    assert q.sum() == pytest.approx(d["budget"], rel=1e-9) and np.all((q > 0) & (q <= 1))
    assert rows["design.designed"]["value"] == jc.tau_dagger(jc.IIDModel(g, q)).tau
    assert rows["design.uniform"]["value"] == jc.tau_dagger(jc.IIDModel(g, 0.5)).tau
    assert rows["design.designed"]["value"] >= rows["design.uniform"]["value"]


def test_bad_input(tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), "--size", "tiny", "--full"]) == 2
    assert "--full conflicts" in capsys.readouterr().err
    assert main(["reproduce", "--out", str(tmp_path), "--only", "figure9", "--quiet"]) == 2
    assert "only must name" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["reproduce", "--out", str(f), "--size", "tiny", "--quiet"]) == 2
    assert "must be a folder" in capsys.readouterr().err
    with pytest.raises(jc.InputError, match="size must be one of tiny, default, full"):
        jc.reproduction_size("huge")


def test_size_from_environment(monkeypatch):
    monkeypatch.setenv("JAXCONS_NB_SIZE", "tiny")
    assert jc.reproduction_size().name == "tiny"
    monkeypatch.setenv("JAXCONS_NB_SIZE", "")
    assert jc.reproduction_size().name == "default"
    monkeypatch.setenv("JAXCONS_NB_SIZE", "bogus")
    with pytest.raises(jc.InputError, match="JAXCONS_NB_SIZE"):
        jc.reproduction_size()
