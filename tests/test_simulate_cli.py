"""`jaxcons simulate` and `jaxcons demo` (in-process, small sizes)."""

import json

import numpy as np
import pytest

import jaxcons as jc
from jaxcons._cli import main

BASE = [
    "simulate",
    "--graph",
    "paper4",
    "--model",
    "iid",
    "--q",
    "0.5",
    "--tau",
    "1.0",
    "--x0",
    "5,2,1,1",
    "--paths",
    "3000",
    "--steps",
    "8",
    "--seed",
    "0",
]


def test_json_stdout_alone_and_matches_library(capsys):
    assert main(BASE + ["--json", "-"]) == 0
    out = capsys.readouterr().out
    doc = json.loads(out)  # stdout holds the JSON document alone
    names = [f["name"] for f in doc["schema"]["fields"]]  # table layout (SimulationResult.to_dict)
    for key in ("k", "mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "frac_below_eps"):
        assert key in names
    assert "metadata" in doc and len(doc["data"]) == 9
    assert doc["metadata"]["paths"] == 3000 and doc["metadata"]["seed"] == 0
    r = jc.simulate(
        jc.IIDModel(jc.paper4(), 0.5),
        1.0,
        [5, 2, 1, 1],
        paths=3000,
        steps=8,
        seed=0,
        progress=False,
    )
    assert np.array_equal(jc.SimulationResult.from_dict(doc).mean_d2, r.mean_d2)


def test_table_plot_and_markov(tmp_path, capsys):
    png = tmp_path / "f.png"
    args = (
        BASE[:4]
        + ["markov", "--p", "0.6", "--q", "0.9", "--tau-seq", "0.5,1.2", "--variant", "exp"]
        + BASE[9:]
        + ["--plot", str(png), "--json", str(tmp_path / "r.json")]
    )
    assert main(args) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0].startswith("estimator: ") and "mean_X2" in lines[1]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["metadata"]["model"]["kind"] == "markov"
    assert doc["metadata"]["schedule"]["variant"] == "exp"


def test_nonfinite_written_as_strings(tmp_path):
    path = tmp_path / "d.json"
    assert (
        main(
            [
                "simulate",
                "--graph",
                "complete:4",
                "--q",
                "0.9",
                "--tau",
                "40",
                "--x0",
                "1,0,0,0",
                "--paths",
                "600",
                "--steps",
                "40",
                "--estimator",
                "plain",
                "--exact",
                "off",
                "--quiet",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    doc = json.loads(path.read_text())
    # strict JSON: null in the table, the kind of non-finite value under "nonfinite"
    assert "nan" in doc["nonfinite"]["mean_X2"].values()
    assert any(row["mean_X2"] is None for row in doc["data"])
    assert doc["first_nonfinite_step"] is not None


@pytest.mark.parametrize(
    "extra,msg",
    [
        (["--paths", "0"], "paths must be an integer"),
        (["--x0", "1,2"], "--x0 has 2 values, the graph has 4 nodes"),
        (["--x-init", "normal"], "--x0 cannot be combined"),
        (["--plot", "f.pdf"], "--plot must name a .png"),
        (["--dtype", "float64", "--eps", "-1"], "eps must be a finite number"),
    ],
)
def test_bad_input_one_line_exit_2(extra, msg, capsys):
    assert main(BASE + extra) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1 and "Traceback" not in err


def test_demo_small(tmp_path, capsys):
    assert (
        main(["demo", "--out", str(tmp_path), "--paths", "2000", "--steps", "10", "--quiet"]) == 0
    )
    out = capsys.readouterr().out
    assert "tau=1.14" in out and (tmp_path / "demo.png").exists()
    assert (tmp_path / "demo_tau1.14.json").exists()


def test_killed_process_resumes_to_the_uninterrupted_result(tmp_path):
    """SIGKILL mid-run (no chance to clean up), then the same command resumes from the checkpoint
    and gives bitwise the numbers of a run that was never interrupted."""
    import os
    import signal
    import subprocess
    import sys
    import time

    ck = tmp_path / "run.ckpt"
    args = [
        "simulate",
        "--graph",
        "paper4",
        "--q",
        "0.5",
        "--tau",
        "1.0",
        "--x0",
        "5,2,1,1",
        "--paths",
        "2000000",  # long enough to be killed mid-run by the native kernel (~3e8 steps/s)
        "--steps",
        "100",
        "--chunk-size",
        "16384",
        "--estimator",
        "plain",
        "--exact",
        "off",
        "--quiet",
    ]
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="1")
    cmd = [sys.executable, "-m", "jaxcons", *args]
    proc = subprocess.Popen(
        cmd + ["--checkpoint", str(ck)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while not ck.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        time.sleep(0.2)  # a few more chunks
        killed = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert ck.exists()
    assert killed, "the run finished before it could be killed; make it longer"
    resumed = subprocess.run(
        cmd + ["--checkpoint", str(ck), "--json", str(tmp_path / "a.json")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    fresh = subprocess.run(
        cmd + ["--json", str(tmp_path / "b.json")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert fresh.returncode == 0, fresh.stderr[-2000:]
    a = json.loads((tmp_path / "a.json").read_text())
    b = json.loads((tmp_path / "b.json").read_text())
    for key in ("mean_X", "se_X", "mean_X2", "se_X2", "mean_d2", "se_d2", "frac_below_eps"):
        assert [r[key] for r in a["data"]] == [r[key] for r in b["data"]], key


def test_exact_column_on_and_off_and_csv(tmp_path, capsys):
    """The exact E||d(k)||^2 column: at k = 0 it is ||J x0||^2 = 10.75 for x0 = (5, 2, 1, 1)."""
    csv_path = tmp_path / "t.csv"
    assert main(BASE + ["--exact", "on", "--json", "-", "--csv", str(csv_path)]) == 0
    doc = json.loads(capsys.readouterr().out)
    r = jc.SimulationResult.from_dict(doc)
    assert r.exact_d2 is not None and r.exact_d2[0] == pytest.approx(10.75, rel=1e-12)
    assert np.allclose(r.exact_X2_lo, r.exact_d2 / 4) and np.allclose(r.exact_X2_hi, 2 * r.exact_d2)
    # the Monte Carlo mean agrees with the exact value within 5 standard errors at every step
    ok = r.se_d2 > 0
    assert np.all(np.abs(r.mean_d2 - r.exact_d2)[ok] < 5 * r.se_d2[ok])
    header, *rows = csv_path.read_text().splitlines()
    names = header.split(",")
    assert len(rows) == 9 and "exact_d2" in names
    assert [float(x.split(",")[names.index("exact_d2")]) for x in rows] == r.exact_d2.tolist()
    assert main(BASE + ["--exact", "off", "--json", "-"]) == 0
    assert jc.SimulationResult.from_dict(json.loads(capsys.readouterr().out)).exact_d2 is None


def test_kernel_option(capsys):
    """`--kernel xla` runs the XLA program, `--kernel native` the compiled kernel (where it is
    built; otherwise one line naming why, exit 2); both estimate the same moments."""
    plain = BASE + ["--estimator", "plain", "--json", "-"]
    assert main(plain + ["--kernel", "xla"]) == 0
    dx = json.loads(capsys.readouterr().out)
    assert dx["metadata"]["kernel"] == "xla"
    code = main(plain + ["--kernel", "native"])
    out, err = capsys.readouterr()
    if not jc.native_status().available:
        assert code == 2 and "kernel='native' cannot run" in err
        return
    assert code == 0
    dn = json.loads(out)
    assert dn["metadata"]["kernel"].startswith("native (")
    xn = jc.SimulationResult.from_dict(dn).mean_X2
    xx = jc.SimulationResult.from_dict(dx).mean_X2
    np.testing.assert_allclose(xn, xx, rtol=1e-5)


def test_rng_option(capsys):
    """`--rng` picks the generator (recorded in the metadata; other paths than another
    generator's for the same seed), the default is `auto` (xoshiro128++ for this plain run on
    paper4, the same paths as naming it), and an unknown name is refused."""
    plain = BASE + ["--estimator", "plain", "--kernel", "xla", "--json", "-"]
    assert main(plain + ["--rng", "threefry2x32-20"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["metadata"]["rng"] == "threefry2x32-20"
    assert main(plain) == 0
    d0 = json.loads(capsys.readouterr().out)
    assert d0["metadata"]["rng"] == "xoshiro128++"
    assert main(plain + ["--rng", "xoshiro128++"]) == 0
    d1 = json.loads(capsys.readouterr().out)
    a = jc.SimulationResult.from_dict(d).mean_X2
    b = jc.SimulationResult.from_dict(d0).mean_X2
    assert not np.array_equal(a, b)
    np.testing.assert_array_equal(b, jc.SimulationResult.from_dict(d1).mean_X2)
    assert main(BASE + ["--rng", "mt19937"]) == 2
    assert "argument --rng: invalid choice: 'mt19937'" in capsys.readouterr().err
