"""`jaxcons reproduce --size tiny` end to end, and its numbers against the analysis functions.

One run of the command line (in-process, module-scoped) writes every figure and report.md; the
tests then recompute the report's numbers with the public analysis functions and compare. Where an
independent value is known (tau_dagger of paper4 = 1.06886 and of the designed reliabilities, by
brute-force enumeration of the 2^|E| subgraphs below; of the 3-cycle 15/13 in closed form), it is
checked too, so a report that merely agreed with a wrong engine would still fail.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import jaxcons as jc
from jaxcons._cli import main
from jaxcons.reproduce import EXPERIMENTS, api
from jaxcons.reproduce.report import _cell as cell
from jaxcons.reproduce.report import fmt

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
    assert abs(td.tau - 1.06886) < 1e-5  # the paper's 1.07; brute force in test_design_numbers
    rho107 = jc.spectral_radius(model, 1.07).rho
    assert rows["s61.rho_at_1.07"]["value"] == rho107 and rho107 > 1.0
    K = d["steps"]
    for run_ in d["runs"]:
        tau = run_["tau"]
        assert rows[f"s61.rho_{tau}"]["value"] == jc.spectral_radius(model, tau).rho
        ex = _exact_d2(model, tau, d["x0"], K)
        br = rows[f"s61.exact_X2_{tau}"]["value"]
        np.testing.assert_allclose([br["lo"], br["hi"]], [ex[K] / 4, 2 * ex[K]], rtol=1e-12)
        # the plain run is what jc.simulate gives for its seed, bitwise
        res = _simulate(model, tau, d, run_, paths=d["paths"], keep=len(run_["kept_X"][0]))
        mc = rows[f"s61.mc_X2_{tau}"]["value"]
        assert mc["mean"] == res.mean_X2[K] and mc["se"] == res.se_X2[K]
        np.testing.assert_array_equal(np.asarray(run_["plain"]["mean_X2"], float), res.mean_X2)
        lo, hi = ex / 4, 2 * ex
        outside = ~((res.mean_X2 >= lo) & (res.mean_X2 <= hi))
        assert mc["outside_at"] == (int(np.argmax(outside)) if outside.any() else None)
        if run_["guided"] is None:
            assert not api.has_guided()
            continue
        # the guided run likewise, and it agrees with the exact E||d(k)||^2 at every k: |z| < 4
        g = _simulate(model, tau, d, run_, paths=d["guided_paths"], estimator="guided")
        assert g.estimator == "guided"
        gm = rows[f"s61.guided_X2_{tau}"]["value"]
        assert gm["mean"] == g.mean_X2[K] and gm["se"] == g.se_X2[K]
        # within 4 standard errors plus the rounding of float32 states (1e-5 relative)
        err = np.abs(g.mean_d2[1:] - ex[1:])
        assert np.all(err <= 4 * g.se_d2[1:] + 1e-5 * ex[1:]), err / g.se_d2[1:]
        z = (g.mean_d2[1:] - ex[1:]) / g.se_d2[1:]
        assert rows[f"s61.guided_z_{tau}"]["value"] == pytest.approx(np.max(np.abs(z)))
    # the plain estimate at tau = 1 lies in the exact bracket, within 4 standard errors
    r1 = rows["s61.mc_X2_1.0"]["value"]
    b1 = rows["s61.exact_X2_1.0"]["value"]
    assert b1["lo"] - 4 * r1["se"] <= r1["mean"] <= b1["hi"] + 4 * r1["se"]


def _simulate(model, tau, d, run_, *, paths, keep=0, estimator=None):
    kw = {} if estimator is None else {"estimator": estimator}
    if api.has_guided() and estimator is None:
        kw["estimator"] = "plain"
    return jc.simulate(
        model,
        tau,
        d["x0"],
        paths=paths,
        steps=d["steps"],
        seed=run_["seed"],
        keep_paths=keep,
        progress=False,
        **kw,
    )


def _exact_d2(model, tau, x0, steps):
    return np.asarray(jc.exact_second_moments(model, tau, x0, steps=steps).d2)


def test_cycle_numbers(run):
    _, _, rows, data = run
    d = data["cycles_iid"]
    ns = d["curve"]["N"]
    for n, val in zip(ns, d["curve"]["tau_dagger"], strict=True):
        assert val == jc.tau_dagger(jc.IIDModel(jc.cycle(n), 0.6)).tau
    assert rows["c_iid.tau_dagger_N3"]["value"] == d["curve"]["tau_dagger"][0]
    assert abs(rows["c_iid.tau_dagger_N3"]["value"] - 15 / 13) < 1e-8  # closed form
    assert rows[f"c_iid.tau_dagger_N{ns[-1]}"]["value"] == d["curve"]["tau_dagger"][-1]
    # the paper's N = 3 intervals: the smaller converges (its caption has the order wrong)
    assert rows["c_iid.n3_rho_1.1"]["value"] < 1 < rows["c_iid.n3_rho_1.2"]["value"]

    m = data["cycles_markov"]
    for n, val in zip(m["curve"]["N"], m["curve"]["tau_dagger"], strict=True):
        assert val == jc.tau_dagger(jc.MarkovModel(jc.cycle(n), 0.6, 0.9)).tau
    # brute force: the Markov second-moment operator over the 2^3 edge modes, below
    assert abs(rows["c_mk.tau_dagger_N3"]["value"] - 1.0531) < 1e-4
    assert rows["c_mk.n3_rho_1.0"]["value"] < 1 < rows["c_mk.n3_rho_1.1"]["value"]
    assert rows["c_mk.stationary"]["value"] == pytest.approx(0.6, abs=1e-12)


def test_almost_sure_numbers(run):
    _, _, rows, data = run
    d = data["almost_sure"]
    model = jc.IIDModel(jc.paper4(), 0.5)
    b = jc.almost_sure_bounds(model)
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


# ------------------------------------------------ brute force: enumerate the 2^|E| edge modes
def _modes(n, edges):
    """Every edge mode s in {0,1}^E with the consensus-error map J W_s = J (I - tau L_s) split as
    (J, J L_s): shapes (2^E, E) and (2^E, n, n)."""
    modes = np.array(list(itertools.product((0, 1), repeat=len(edges))), bool)
    JL = np.zeros((len(modes), n, n))
    J = np.eye(n) - 1.0 / n
    for m, s in enumerate(modes):
        L = np.zeros((n, n))
        for on, (j, i) in zip(s, edges, strict=True):
            if on:
                L[i, i] += 1.0
                L[i, j] -= 1.0
        JL[m] = J @ L
    return modes, J, JL


def _rho_iid(n, edges, q, taus):
    """rho of E[(J W) (x) (J W)] for each row of q (G, E) and tau (G,), i.i.d. edges."""
    modes, J, JL = _modes(n, edges)
    q = np.atleast_2d(q)
    M = 0.0
    for s, jl in zip(modes, JL, strict=True):
        p = np.prod(np.where(s, q, 1 - q), axis=1)
        JW = J - taus[:, None, None] * jl
        M = M + p[:, None, None] * np.einsum("gab,gcd->gacbd", JW, JW).reshape(len(q), n * n, -1)
    return np.abs(np.linalg.eigvals(M)).max(axis=1)


def _rho_markov(n, edges, p, q, tau):
    """rho of the Markov second-moment operator Q'_{s'} = sum_s P(s'|s) (J W_s) Q_s (J W_s)'."""
    modes, J, JL = _modes(n, edges)
    on_on = np.where(modes[:, None, :], np.where(modes[None, :, :], 1 - p, p), 0.0)
    off = np.where(modes[None, :, :], q, 1 - q)
    P = np.prod(np.where(modes[:, None, :], on_on, off), axis=2)  # P[s, s']
    blocks = [np.kron(J - tau * jl, J - tau * jl) for jl in JL]
    M = np.block([[P[s, t] * blocks[s] for s in range(len(modes))] for t in range(len(modes))])
    return np.abs(np.linalg.eigvals(M)).max()


def _bisect(rho_of, lo, hi, iters=50):
    """The tau in [lo, hi] where rho crosses 1 (rho(lo) < 1 < rho(hi)), vectorised."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    assert np.all(rho_of(lo) < 1) and np.all(rho_of(hi) > 1)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        up = rho_of(mid) > 1
        lo, hi = np.where(up, lo, mid), np.where(up, mid, hi)
    return 0.5 * (lo + hi)


def _tau_dagger_iid(n, edges, q):
    q = np.atleast_2d(q)
    return _bisect(lambda t: _rho_iid(n, edges, q, t), np.full(len(q), 0.3), np.full(len(q), 4.0))


def test_thresholds_by_brute_force(run):
    # The report's thresholds against an independent enumeration of the edge modes.
    _, _, rows, data = run
    p4 = jc.paper4()
    td = _tau_dagger_iid(4, p4.edges, [0.5] * 4)[0]
    assert rows["s61.tau_dagger"]["value"] == pytest.approx(td, abs=1e-9)
    c3 = jc.cycle(3)
    t_mk = _bisect(lambda t: _rho_markov(3, c3.edges, 0.6, 0.9, float(t)), 0.5, 2.0)
    assert rows["c_mk.tau_dagger_N3"]["value"] == pytest.approx(float(t_mk), abs=1e-9)


def test_design_numbers(run):
    # Independent truths: the designed threshold by enumeration, and near-optimality against a
    # brute-force grid of the budget set {q in [0, 1]^4 : sum q = 2} (step 0.2; grid points
    # without a directed spanning tree, q = 0 on edge 0->1, 1->2 or 2->3, left out).
    _, _, rows, data = run
    d = data["design"]
    g = jc.paper4()
    q = np.asarray(d["q_designed"], float)
    assert q.sum() == pytest.approx(d["budget"], rel=1e-9) and np.all((q >= 0) & (q <= 1))
    designed = rows["design.designed"]["value"]
    assert designed == pytest.approx(_tau_dagger_iid(4, g.edges, q)[0], abs=1e-8)
    assert rows["design.uniform"]["value"] == pytest.approx(
        _tau_dagger_iid(4, g.edges, [0.5] * 4)[0], abs=1e-9
    )
    steps = np.arange(6) * 0.2
    grid = np.array(
        [
            c
            for c in itertools.product(steps, repeat=4)
            if abs(sum(c) - 2) < 1e-9 and min(c[0], c[1], c[3]) > 0
        ]
    )
    best = _tau_dagger_iid(4, g.edges, grid).max()
    # the grid's best (the face q_{2->1} = 0, where the graph is the path 0->1->2->3) is ~2
    assert best - 0.05 <= designed <= best + 0.01, (designed, best)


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


def test_import_jaxcons_is_light():
    # `import jaxcons` loads neither the reproduction nor matplotlib; `jc.reproduce` loads it on
    # first use, and the module is callable as the function.
    code = (
        "import sys, jaxcons as jc\n"
        "assert 'jaxcons.reproduce' not in sys.modules, 'reproduce imported'\n"
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported'\n"
        "assert jc.reproduction_size('tiny').name == 'tiny'\n"
        "import jaxcons.reproduce as R\n"
        "assert jc.reproduce is R and R.reproduce.__name__ == 'reproduce' and callable(R)\n"
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported by jaxcons.reproduce'\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_demo_bad_arguments_leave_nothing(tmp_path, capsys):
    # Validated before the folder is made: a bad argument leaves no (empty) folder behind.
    for argv, msg in (
        (["--paths", "0"], "paths must be"),
        (["--guided-paths", "-3"], "--guided-paths must be"),
        (["--steps", "0"], "steps must be"),
        (["--seed", "-1"], "seed must be"),
    ):
        out = tmp_path / "demo-out"
        assert main(["demo", "--out", str(out), "--quiet", *argv]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
        assert not out.exists()
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["demo", "--out", str(f), "--quiet"]) == 2
    assert "must be a folder" in capsys.readouterr().err and f.read_text() == "x"
    # so does reproduce, and an empty --only item is refused rather than read as "everything"
    out = tmp_path / "repro-out"
    assert main(["reproduce", "--out", str(out), "--only", "", "--quiet"]) == 2
    assert "no empty item" in capsys.readouterr().err and not out.exists()
