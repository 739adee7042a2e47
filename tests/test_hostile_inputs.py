"""Inputs that could be read two ways are refused, not guessed; every message names the input.

Graph files (byte-order marks, headers, weights given twice, duplicated keys, Python-only number
forms), networkx attributes, `--x0 FILE`, options that override each other, environment
variables, and library messages shown in the command line's words.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shlex
import subprocess
import sys

import networkx as nx
import numpy as np
import pytest

import jaxcons as jc
from jaxcons._cli import cli_spelling, main
from jaxcons._environment import check_environment

SIM = "simulate --paths 64 --steps 3 --quiet --estimator plain --exact off"


def run_cli(capsys, argv: str):
    rc = main(shlex.split(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(capsys, argv: str, needle: str, status: int = 2) -> str:
    rc, out, err = run_cli(capsys, argv)
    lines = err.strip().splitlines()
    assert rc == status, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


# ------------------------------------------------------------------------------ graph files
def test_a_byte_order_mark_is_read_not_taken_for_a_header(folder):
    (folder / "bom.csv").write_bytes("\ufeff0,1\n1,2\n2,0\n".encode())
    (folder / "bom.json").write_bytes("\ufeff[[0, 1], [1, 0]]".encode())
    assert jc.Graph.from_file("bom.csv").edges == ((0, 1), (1, 2), (2, 0))
    assert jc.Graph.from_file("bom.json").edges == ((0, 1), (1, 0))
    (folder / "bomh.csv").write_bytes("\ufeffsrc,dst\n0,1\n1,0\n".encode())
    assert jc.Graph.from_file("bomh.csv").edges == ((0, 1), (1, 0))


@pytest.mark.parametrize(
    "header", ["O,1", "src,dst,w", "src,src", "from,to", "dst,weight", "a,b,c,d"]
)
def test_a_first_line_that_is_neither_an_edge_nor_a_documented_header_is_refused(folder, header):
    (folder / "g.csv").write_text(f"{header}\n0,1\n1,0\n")
    with pytest.raises(jc.GraphError) as info:
        jc.Graph.from_file("g.csv")
    msg = str(info.value)
    assert msg.startswith("g.csv, line 1:") and repr(header) in msg
    assert "src, dst and optionally weight" in msg


@pytest.mark.parametrize(
    "header, rows",
    [
        ("dst,src", ["1,0", "2,1", "0,2"]),
        ("DST , SRC", ["1,0", "2,1", "0,2"]),
        ("target,source,weight", ["1,0,2", "2,1,3", "0,2,4"]),
        ("weight,dst,src", ["2,1,0", "3,2,1", "4,0,2"]),
    ],
)
def test_header_names_are_honoured_in_any_order(folder, header, rows):
    (folder / "g.csv").write_text(header + "\n" + "\n".join(rows) + "\n")
    g = jc.Graph.from_file("g.csv")
    assert g.edges == ((0, 1), (1, 2), (2, 0))  # not reversed
    want = [2.0, 3.0, 4.0] if "weight" in header else [1.0, 1.0, 1.0]
    assert np.asarray(g.weights).tolist() == want


def test_a_header_row_width_is_enforced_and_a_late_header_is_an_error(folder):
    (folder / "g.csv").write_text("src,dst\n0,1\n1,0,2\n")
    with pytest.raises(jc.GraphError, match=r"g.csv, line 3: expected 2 values \(header src,dst\)"):
        jc.Graph.from_file("g.csv")
    (folder / "h.csv").write_text("0,1\nsrc,dst\n1,0\n")
    with pytest.raises(jc.GraphError, match=r"h.csv, line 2: node ids must be integers"):
        jc.Graph.from_file("h.csv")


@pytest.mark.parametrize(
    "row, needle",
    [
        ("1_0,1", "line 2: node ids must be integers, got '1_0'"),
        ("0,1,1_0", "line 2: the weight must be a number, got '1_0'"),
        ("0,１", "line 2: node ids must be integers"),  # a fullwidth digit
        ("0,1,0x10", "the weight must be a number, got '0x10'"),
        ("0,1,inf", "line 2: weight must be finite and > 0, got inf"),
        ("0,1.5", "line 2: node ids must be integers, got '1.5'"),
    ],
)
def test_python_only_number_forms_are_refused_in_files(folder, row, needle):
    (folder / "g.csv").write_text(f"1,0\n{row}\n")
    with pytest.raises(jc.GraphError) as info:
        jc.Graph.from_file("g.csv")
    assert needle in str(info.value) and str(info.value).startswith("g.csv, line 2")


def test_integral_ids_written_as_floats_are_read_the_same_by_both_readers(folder):
    (folder / "g.csv").write_text("0.0,1\n1,2e0\n2,0\n")
    (folder / "g.json").write_text("[[0.0, 1], [1, 2.0], [2, 0]]")
    assert jc.Graph.from_file("g.csv").edges == jc.Graph.from_file("g.json").edges
    # the node count too: `4.0` as the ids may be written; `4.5`, `true`, `-1` refused
    (folder / "n.json").write_text('{"n": 4.0, "edges": [[0, 1], [1, 2], [2, 3], [3, 0]]}')
    assert jc.Graph.from_file("n.json").n == 4
    for n in ("4.5", "true", "-1", "1e300"):
        (folder / "n.json").write_text(f'{{"n": {n}, "edges": [[0, 1], [1, 0]]}}')
        with pytest.raises(jc.GraphError, match=r"n.json: ('n' must be an integer|n \(number)"):
            jc.Graph.from_file("n.json")


@pytest.mark.parametrize(
    "doc, needle",
    [
        ('{"edges": [[0, 1, 2.0], [1, 0]], "weights": [1, 2]}', "weights given twice"),
        ('{"edges": [{"src": 0, "dst": 1, "weight": 3}], "weights": [1]}', "weights given twice"),
        ('{"edges": [[0, 1], [1, 0]], "edges": [[0, 1]]}', "the key 'edges' appears twice"),
        ('[{"src": 0, "dst": 1, "src": 1}]', "the key 'src' appears twice"),
        ('{"edges": [[0, 1], [1, 0]], "wieghts": [1, 2]}', "unknown key 'wieghts'"),
        ('[{"source": 0, "target": 1}]', "edge 0 must have the keys 'src', 'dst'"),
        ('{"edges": [[0, 1], [1, 0]], "weights": ["1", "2"]}', "'weights' index 0 must be a"),
        ('{"edges": [[0, 1], [1, 0]], "weights": [1, true]}', "'weights' index 1 must be a number"),
        ("[[0, 1], [1, true]]", "edge 1 must hold numbers"),
        ('[[0, 1], [1, "0"]]', "edge 1 must hold numbers"),
        ('{"edges": [[0, 1], [1, 0]], "weights": [1, -2]}', "weights must lie in (0, inf)"),
    ],
)
def test_json_conflicts_and_non_numbers_are_refused_naming_the_file(folder, doc, needle):
    (folder / "g.json").write_text(doc)
    with pytest.raises(jc.GraphError) as info:
        jc.Graph.from_file("g.json")
    assert str(info.value).startswith("g.json: ") and needle in str(info.value)


def test_graph_file_errors_on_the_command_line_are_one_line(folder, capsys):
    (folder / "g.csv").write_text("O,1\n0,1\n1,0\n")
    one_line_error(capsys, f"{SIM} --x0 1,2 --graph g.csv", "--graph: g.csv, line 1: 'O,1'")
    (folder / "w.json").write_text('{"edges": [[0, 1], [1, 0]], "weights": ["1", "2"]}')
    one_line_error(capsys, "threshold --graph w.json", "--graph: w.json: 'weights' item 1")


# ------------------------------------------------------------------------------ numbers, CLI
@pytest.mark.parametrize(
    "argv, needle",
    [
        (f"{SIM} --x0 5,2,1,1_0", "--x0 must be comma-separated numbers, got '1_0'"),
        ("simulate --x0 5,2,1,1 --paths 1_000", "argument --paths: expected an integer"),
        ("threshold --weights 1,1,1,1_0", "--weights must be comma-separated numbers"),
        ("threshold --tau 1_0 --radius-at", "argument --tau"),
        ("threshold --graph cycle:1_0", "graph spec 'cycle:1_0': N must be an integer"),
        ("threshold --graph er:10:0_5:1", "graph spec 'er:10:0_5:1': P must be a number"),
    ],
)
def test_python_only_number_forms_are_refused_on_the_command_line(folder, capsys, argv, needle):
    one_line_error(capsys, argv, needle)


def test_q_and_q_node_together_are_refused_like_the_api(folder, capsys):
    with pytest.raises(jc.ModelError):
        jc.IIDModel(jc.paper4(), 0.9, q_node=[0.5] * 4)
    one_line_error(
        capsys, f"{SIM} --x0 5,2,1,1 --q 0.9 --q-node 0.5,0.5,0.5,0.5", "--q and --q-node"
    )
    # Typing the default value is still giving the option.
    one_line_error(capsys, f"{SIM} --x0 5,2,1,1 --q 0.5 --q-node 0.5,0.5,0.5,0.5", "--q-node")
    rc, out, err = run_cli(capsys, "threshold --q-node 0.5,0.6,0.7,0.8 --json -")
    assert rc == 0, err


@pytest.mark.parametrize("grid", ["11", "5", "3"])
def test_grid_without_find_threshold_is_refused_whatever_its_value(folder, capsys, grid):
    one_line_error(
        capsys,
        f"lyapunov --tau 0.5 --paths 16 --steps 4 --burn-in 0 --quiet --grid {grid}",
        "--grid is only for --find-threshold",
    )


# ---------------------------------------------------------------------------- networkx input
@pytest.mark.parametrize(
    "attrs, error, needle",
    [
        (dict(weight="2"), jc.GraphError, "the attribute 'weight' must be a real number, got '2'"),
        (dict(weight=None), jc.GraphError, "'weight' must be a real number, got None"),
        (dict(weight=True), jc.GraphError, "'weight' must be a real number, got True"),
        (dict(q="0.3"), jc.ModelError, "the attribute 'q' must be a real number, got '0.3'"),
        (dict(q=False), jc.ModelError, "the attribute 'q' must be a real number, got False"),
    ],
)
def test_networkx_attributes_must_be_numbers_and_the_edge_is_named(attrs, error, needle):
    g = nx.DiGraph()
    g.add_edge("a", "b", **attrs)
    g.add_edge("b", "a", **attrs)
    with pytest.raises(error) as info:
        jc.IIDModel(g)
    assert needle in str(info.value) and "networkx edge ('a', 'b')" in str(info.value)


def test_networkx_numeric_attributes_still_work():
    g = nx.DiGraph()
    g.add_edge(0, 1, weight=2, q=0.3)
    g.add_edge(1, 0, weight=np.float32(1.5), q=np.float64(0.8))
    m = jc.IIDModel(g)
    assert np.asarray(m.graph.weights).tolist() == [2.0, 1.5]
    assert np.asarray(m.q).tolist() == [0.3, 0.8]


# ---------------------------------------------------------------------------------- --x0 FILE
def _x0_files(folder):
    np.save(folder / "x.npy", np.array([5.0, 2.0, 1.0, 1.0]))
    np.save(folder / "xi.npy", np.array([5, 2, 1, 1]))
    (folder / "x.csv").write_text("5\n2\n  1.0 \n1e0\n\n")
    (folder / "xb.csv").write_bytes("\ufeff# initial state\n5\n2\n1\n1\n".encode())


@pytest.mark.parametrize("x0", ["x.npy", "xi.npy", "x.csv", "xb.csv"])
def test_x0_from_a_file_gives_the_same_numbers_as_the_list(folder, capsys, x0):
    _x0_files(folder)
    runs = []
    for value in ("5,2,1,1", x0):
        rc, out, err = run_cli(capsys, f"{SIM} --x0 {value} --json -")
        assert rc == 0, err
        runs.append(json.loads(out))
    assert runs[0]["data"] == runs[1]["data"]  # every statistic, every step
    assert runs[0]["metadata"]["x0"] == runs[1]["metadata"]["x0"] == [5.0, 2.0, 1.0, 1.0]


def test_x0_file_on_lyapunov_gives_the_same_numbers_as_the_list(folder, capsys):
    _x0_files(folder)
    cmd = "lyapunov --tau 0.5 --paths 32 --steps 8 --burn-in 0"
    outs = []
    for value in ("5,2,1,1", "x.npy", "x.csv"):
        rc, out, err = run_cli(capsys, f"{cmd} --x0 {value} --json -")
        assert rc == 0, err
        outs.append(json.loads(out))
    assert outs[0] == outs[1] == outs[2]
    one_line_error(capsys, f"{cmd} --x0 short.csv", "--x0 short.csv: cannot read the file")
    one_line_error(capsys, f"{cmd} --x0 5,2,1", "--x0 has 3 values, the graph has 4 nodes")


def test_classify_refuses_x0_instead_of_failing_inside(folder, capsys):
    _x0_files(folder)
    for value in ("5,2,1,1", "x.npy"):
        one_line_error(
            capsys,
            f"classify --tau 0.5 --no-lyapunov --x0 {value}",
            "--x0 is not an option of classify",
        )


@pytest.mark.parametrize(
    "name, content, needle",
    [
        ("short.csv", "5\n2\n1\n", "--x0 short.csv has 3 values, the graph has 4 nodes"),
        ("long.npy", np.ones(5), "--x0 long.npy has 5 values, the graph has 4 nodes"),
        ("nan.csv", "5\nnan\n1\n1\n", "--x0 nan.csv: values must be finite, got nan (value 2)"),
        ("inf.npy", np.array([1, np.inf, 1, 1]), "values must be finite, got inf (value 2)"),
        ("two.csv", "5,2\n1\n1\n", "--x0 two.csv, line 1: expected one number per line"),
        ("word.csv", "5\n2\nx\n1\n", "--x0 word.csv, line 3: expected one number per line"),
        ("sep.csv", "5\n2\n1_0\n1\n", "--x0 sep.csv, line 3: expected one number per line"),
        ("empty.csv", "\n# nothing\n", "--x0 empty.csv: no values found"),
        ("m.npy", np.ones((2, 2)), "--x0 m.npy: expected a 1-D array (one value per node)"),
        ("s.npy", np.array(["a", "b", "c", "d"]), "--x0 s.npy: expected real numbers"),
        ("c.npy", np.ones(4, complex), "--x0 c.npy: expected real numbers"),
        ("o.npy", None, "--x0 o.npy: not a .npy file of numbers"),
        ("x.txt", "5\n2\n1\n1\n", "--x0 x.txt: unsupported file type '.txt'"),
        ("missing.csv", False, "--x0 missing.csv: cannot read the file: No such file"),
        ("big.npy", np.array([1e39, 0, 0, 0]), "overflows float32"),
    ],
)
def test_bad_x0_files_are_refused_naming_the_file_and_the_problem(
    folder, capsys, name, content, needle
):
    path = folder / name
    if isinstance(content, str):
        path.write_text(content)
    elif isinstance(content, np.ndarray):
        np.save(path, content)
    elif content is None:  # an object array needs pickle: refused, never unpickled
        np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    dtype = "--dtype float32" if name == "big.npy" else ""
    one_line_error(capsys, f"{SIM} {dtype} --x0 {name}", needle)


def test_x0_fifo_is_refused_without_blocking(folder, capsys):
    os.mkfifo(folder / "p.csv")
    one_line_error(capsys, f"{SIM} --x0 p.csv", "--x0 p.csv: not a regular file")


# ------------------------------------------------------------------------------- environment
def _cli_subprocess(env_extra: dict, args: str = "simulate --x0 5,2,1,1 --paths 64 --steps 3"):
    env = dict(os.environ, **env_extra)
    cmd = [sys.executable, "-m", "jaxcons", *shlex.split(args), "--quiet", "--estimator", "plain"]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize(
    "env, needle",
    [
        ({"JAXCONS_NATIVE": "false"}, "JAXCONS_NATIVE='false' in the environment is not a valid"),
        ({"JAXCONS_NATIVE_ISA": "avx-512"}, "JAXCONS_NATIVE_ISA='avx-512' in the environment is"),
        ({"JAX_PLATFORMS": "nosuch"}, "JAX could not start a backend for JAX_PLATFORMS='nosuch'"),
    ],
)
def test_bad_environment_variables_are_one_line(env, needle):
    r = _cli_subprocess(env)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert needle in lines[0]


def test_jax_platforms_cuda_without_a_cuda_backend_is_not_an_internal_error():
    r = _cli_subprocess({"JAX_PLATFORMS": "cuda"})
    if importlib.util.find_spec("jax_cuda12_plugin") is None:
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, r.stderr
        assert "JAX could not start a backend for JAX_PLATFORMS='cuda'" in lines[0]
    else:  # a CUDA jaxlib is installed: the run works
        assert r.returncode == 0, r.stderr


def test_the_documented_native_switch_value_1_runs():  # 0 is run by the native tests
    r = _cli_subprocess({"JAXCONS_NATIVE": "1"})
    assert r.returncode == 0, r.stderr


def test_jax_num_cpu_devices_not_an_integer_is_named_before_jax_reads_it():
    with pytest.raises(jc.InputError, match=r"JAX_NUM_CPU_DEVICES='abc' in the environment"):
        check_environment({"JAX_NUM_CPU_DEVICES": "abc"})
    check_environment({"JAX_NUM_CPU_DEVICES": "4"})
    check_environment({})
    r = _cli_subprocess({"JAX_NUM_CPU_DEVICES": "abc"})
    assert r.returncode == 2
    # the command line: one line, as its other errors
    assert r.stderr.strip() == (
        "jaxcons: error: JAX_NUM_CPU_DEVICES='abc' in the environment is not an integer: set it "
        "to the number of CPU devices JAX should make (e.g. 4), or unset it"
    )
    # a library import: the InputError itself, before JAX parsed the variable
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="abc")
    lib = subprocess.run(
        [sys.executable, "-c", "import jaxcons"], env=env, capture_output=True, text=True
    )
    assert lib.returncode == 1 and "jaxcons._errors.InputError: JAX_NUM_CPU_DEVICES" in lib.stderr
    assert "jax/_src" not in lib.stderr


@pytest.mark.parametrize("value", ["0", "-2"])
def test_jax_num_cpu_devices_below_one_is_named_before_jax_reads_it(value):
    # JAX reads these at its first computation and fails to start its CPU backend, which the
    # command line then reported as a missing jaxlib plugin
    with pytest.raises(jc.InputError, match=r"must be an integer >= 1 \(or -1, JAX's default\)"):
        check_environment({"JAX_NUM_CPU_DEVICES": value})
    check_environment({"JAX_NUM_CPU_DEVICES": "-1"})  # JAX's own default


@pytest.mark.parametrize(
    "env, text",
    [
        ({"JAX_NUM_CPU_DEVICES": ""}, "JAX_NUM_CPU_DEVICES is set but empty"),
        ({"JAX_ENABLE_X64": "maybe"}, "JAX_ENABLE_X64='maybe' in the environment is not a truth"),
        ({"JAX_DEBUG_NANS": ""}, "JAX_DEBUG_NANS='' in the environment is not a truth value"),
    ],
)
def test_jax_variables_jax_refuses_at_import_are_named_first(env, text):
    """JAX refuses these values at import with a traceback (an empty device count, a boolean
    flag that is not one of its truth values)."""
    with pytest.raises(jc.InputError, match=text):
        check_environment(env)
    check_environment({"JAX_ENABLE_X64": "True", "JAX_DEBUG_NANS": "0"})
    r = _cli_subprocess(env)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and text in r.stderr, r.stderr


# ---------------------------------------------------------------- messages in the flags' words
def test_library_spellings_become_the_options_of_the_running_subcommand():
    opts = {"--kernel", "--estimator", "--max-gib"}
    assert (
        cli_spelling("use kernel='xla' or 'auto'; or estimator='plain'", opts)
        == "use --kernel xla or 'auto'; or --estimator plain"
    )
    assert cli_spelling("raise max_bytes.", opts) == "raise --max-gib."
    # a byte count in the option's unit (GiB)
    assert cli_spelling("(max_bytes=1073741824)", opts) == "(--max-gib 1)"
    assert cli_spelling("use kernel='xla'", set()) == "use kernel='xla'"  # no such option
    assert cli_spelling("q must lie in (0, 1], got 0", opts) == "q must lie in (0, 1], got 0"


def test_a_refused_kernel_is_explained_with_the_flags(folder, capsys):
    line = one_line_error(
        capsys,
        "simulate --graph paper4 --x-init normal --kernel native --rng philox4x32-10 "
        "--estimator plain --paths 8 --steps 2",
        "--kernel native cannot run",
    )
    assert "--kernel xla" in line and "kernel='" not in line


@pytest.mark.parametrize(
    "argv, start",
    [
        ("threshold --weights 1,2", "--weights must have shape (4,) (one per edge)"),
        ("threshold --weights 1,2,3,-1", "--weights must lie in (0, inf), got -1 (item 4)"),
        ("threshold --q 0.5,0.5", "--q must be a scalar or have shape (4,)"),
        ("threshold --q 1.5", "--q must lie in (0, 1], got 1.5"),
        ("threshold --q-node 1,2,1,1", "--q-node must lie in (0, 1], got 2 (item 2)"),
        ("threshold --model markov --p 0.3,0.2", "--p must be a scalar or have shape (4,)"),
        ("threshold --model markov --p 0.3 --edge-init 2", "--edge-init (per-edge initial"),
    ],
)
def test_model_parameter_errors_name_the_option(folder, capsys, argv, start):
    line = one_line_error(capsys, argv, start)
    assert line.startswith(f"jaxcons threshold: error: {start}")


def test_quoted_csv_cells_are_read_as_their_contents(folder):
    (folder / "q.csv").write_text('"src","dst","weight"\n"0","1","2.5"\n1,0,1\n')
    g = jc.Graph.from_file("q.csv")
    assert g.edges == ((0, 1), (1, 0)) and np.asarray(g.weights).tolist() == [2.5, 1.0]


# ----------------------------------------------------------- probabilities near float64's floor
@pytest.mark.float64
def test_tiny_probabilities_give_the_small_q_limit_or_are_refused():
    # tau_dagger(q) has a finite limit as q -> 0 (A and B of the generalized eigenproblem are
    # both O(q)): at q = 1e-8 the threshold is that limit to about the distance q
    limit = float(jc.tau_dagger_value(jc.IIDModel(jc.paper4(), 1e-8)))
    at_floor = float(jc.tau_dagger_value(jc.IIDModel(jc.paper4(), 1e-300)))
    assert at_floor == pytest.approx(limit, rel=1e-7)
    # below the floor the products of the analysis leave the normal float64 range (at 3e-308
    # the threshold came out orders of magnitude off, exit 0): refused, naming the floor
    for make in (
        lambda: jc.IIDModel(jc.paper4(), 3e-308),
        lambda: jc.IIDModel(jc.paper4(), 1e-320),
        lambda: jc.IIDModel(jc.paper4(), q_node=[0.5, 0.5, 1e-301, 0.5]),
        lambda: jc.MarkovModel(jc.paper4(), 1e-310, 0.5),
        lambda: jc.MarkovModel(jc.paper4(), 0.5, [0.5, 0.5, 0.5, 1e-320]),
    ):
        with pytest.raises(jc.ModelError, match=r"must lie in .* and be at least 1e-300"):
            make()


def test_subnormal_weights_are_refused():
    with pytest.raises(jc.GraphError, match=r"weights must lie in \(0, inf\) and be at least 2.22"):
        jc.Graph(2, [(0, 1), (1, 0)], weights=[1.0, 1e-320])


def test_tiny_probabilities_on_the_command_line_are_one_line(folder, capsys):
    for argv in ("threshold --q 1e-320", "bounds --q 3e-308", "classify --q 1e-310"):
        line = one_line_error(capsys, argv, "--q must lie in (0, 1] and be at least 1e-300")
        assert line.startswith(f"jaxcons {argv.split()[0]}: error:")


def test_a_message_about_a_parameter_starts_with_its_option(folder, capsys):
    # the library says "guided_paths must be ..."; the command line names the flag it was given
    one_line_error(
        capsys, "demo --out d --paths 100 --guided-paths 0 --quiet", "--guided-paths must"
    )
    one_line_error(capsys, "lyapunov --burn-in=-1 --paths 8 --steps 8", "--burn-in must be")
    opts = {"--paths", "--guided-paths"}
    assert cli_spelling("paths must be an integer", opts) == "--paths must be an integer"
    assert cli_spelling("graph must be connected", opts) == "graph must be connected"  # no such
    assert cli_spelling("the paths must be", opts) == "the paths must be"  # not the subject


def test_help_says_each_default_once(capsys):
    # threshold adds "(default: ...)" to every option: not to one whose help already says its
    # default, nor "None" / "False" for options without one
    assert main(["threshold", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert text.count("(default: paper4)") == 1 and "Default 0.5 (default: 0.5)" not in text
    assert "(default: None)" not in text and "(default: False)" not in text
    assert "relative bracket width (default: 1e-10)" in text


@pytest.mark.float64
@pytest.mark.parametrize("tau", [-1.0, 0.0, float("nan"), float("inf")])
def test_spectral_radius_value_refuses_the_taus_spectral_radius_refuses(tau):
    # it returned rho(T_tau) of the formula at tau = -1 (a number > 1) with no error
    m = jc.IIDModel(jc.paper4(), 0.5)
    for f in (jc.spectral_radius, jc.spectral_radius_value):
        with pytest.raises(jc.InputError, match=r"tau must lie in \(0, inf\)"):
            f(m, tau)
