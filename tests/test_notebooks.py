"""Every notebook in notebooks/ executes without error at the `tiny` size, and checks what it shows.

Each notebook asserts its results against an independent truth (the exact second-moment
recursion, closed forms, an enumeration of the edge modes, finite differences), so executing it
is a test of the results, not only of the code paths.

The kernel is the interpreter running the tests: we write a kernel spec whose argv starts with
`sys.executable` into a temporary Jupyter path, so the test does not depend on which kernels the
machine has installed (a user-level `python3` kernel may point at another Python). The size comes
from the environment variable `JAXCONS_NB_SIZE`, which the kernel inherits.

The notebooks run one after another in one kernel (starting a kernel, JAX and the plotting
library takes longer than most notebooks at the tiny size). Before each one the kernel is put back
to a fresh start: its namespace emptied (`%reset`), JAX's float64 mode and the figures as a new
kernel has them, and its working folder the notebook's own scratch folder; a notebook that used a
name defined by another would fail.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import sys

import nbformat
import pytest
from jupyter_client.manager import KernelManager
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
KERNEL = "jaxcons-test-kernel"
TIMEOUT_S = 120  # per cell


@pytest.fixture(scope="module")
def kernel(tmp_path_factory):
    """One kernel for the module's notebooks: `(manager, client)`."""
    jupyter_path = tmp_path_factory.mktemp("jupyter")
    spec_dir = jupyter_path / "kernels" / KERNEL
    spec_dir.mkdir(parents=True)
    spec = {
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "jaxcons tests",
        "language": "python",
    }
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    env = dict(os.environ, JUPYTER_PATH=str(jupyter_path), JAXCONS_NB_SIZE="tiny")
    saved = os.environ.get("JUPYTER_PATH")
    os.environ["JUPYTER_PATH"] = str(jupyter_path)  # where the manager looks the spec up
    try:
        km = KernelManager(kernel_name=KERNEL)
        km.start_kernel(env=env, cwd=str(tmp_path_factory.mktemp("nb")))
    finally:
        if saved is None:
            os.environ.pop("JUPYTER_PATH")
        else:
            os.environ["JUPYTER_PATH"] = saved
    kc = km.client()
    kc.start_channels()
    kc.wait_for_ready(timeout=TIMEOUT_S)
    yield km, kc
    kc.stop_channels()
    km.shutdown_kernel(now=True)


# what a fresh kernel has: an empty namespace, JAX in its default 32-bit mode, no figures; the
# working folder is the notebook's scratch folder (the notebooks write nothing outside it)
FRESH = """\
%reset -f
import os as _os, sys as _sys
if "jax" in _sys.modules:
    _sys.modules["jax"].config.update("jax_enable_x64", False)
if "matplotlib.pyplot" in _sys.modules:
    _sys.modules["matplotlib.pyplot"].close("all")
_os.chdir({path!r})
del _os, _sys
"""


def test_there_are_notebooks():
    names = {p.name for p in NOTEBOOKS}
    for expected in (
        "01_quickstart.ipynb",
        "02_section61_paper4.ipynb",
        "03_cycles_iid.ipynb",
        "04_cycles_markov.ipynb",
        "05_almost_sure.ipynb",
        "06_design.ipynb",
    ):
        assert expected in names


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_committed_without_outputs(nb_path):
    nb = nbformat.read(nb_path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{nb_path.name}: committed with outputs"
            assert cell.execution_count is None


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_checks_what_it_shows(nb_path):
    # A notebook that runs proves little: each one asserts its results against an independent
    # truth, and every plot it draws has a y-axis label and a title.
    nb = nbformat.read(nb_path, as_version=4)
    sources = [c.source for c in nb.cells if c.cell_type == "code"]
    assert sum(src.count("assert ") for src in sources) >= 2, f"{nb_path.name}: no checks"
    for src in sources:
        plots = len(re.findall(r"\.(plot|errorbar|hist|bar|semilogy)\(", src))
        if plots:
            assert re.search(r"(set_ylabel|plt\.ylabel)\(", src), f"{nb_path.name}: no y label"
            assert re.search(r"(set_title|plt\.title)\(", src), f"{nb_path.name}: no title"
    text = "\n".join(c.source for c in nb.cells)
    for outside in ("MATH" + ".md", "shared" + "/"):  # split: this file must not name them either
        assert outside not in text


@pytest.mark.parametrize("nb_path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_executes(nb_path, kernel, tmp_path):
    km, kc = kernel
    reply = kc.execute_interactive(FRESH.format(path=str(tmp_path)), timeout=TIMEOUT_S)
    assert reply["content"]["status"] == "ok", reply["content"]
    nb = nbformat.read(nb_path, as_version=4)
    client = NotebookClient(nb, timeout=TIMEOUT_S, km=km, kernel_name=KERNEL)
    client.kc = kc  # the module's client: the notebook runs in the running kernel
    client.execute()
    # The size really was the tiny one: every notebook prints it in its first code cell.
    first = next(c for c in nb.cells if c.cell_type == "code")
    text = "".join(o.get("text", "") for o in first.outputs if o.get("output_type") == "stream")
    assert "size: tiny" in text, text
