"""Write the notebooks of this folder from the cell sources below (no outputs).

Run `python notebooks/build_notebooks.py` after editing a notebook's cells here; the `.ipynb` files
are generated, committed without outputs, and executed by `tests/test_notebooks.py` at the `tiny`
size (`JAXCONS_NB_SIZE=tiny`). To see the figures, open a notebook in Jupyter and run it; the size
defaults to `default` (a minute or two per notebook on 2 cores), `JAXCONS_NB_SIZE=full` gives the
paper's sizes.
"""

from __future__ import annotations

import pathlib
import textwrap

import nbformat

HERE = pathlib.Path(__file__).resolve().parent

SIZE_CELL = """\
import jaxcons as jc

# The size preset: "tiny" (the test suite), "default", or "full" (the paper's sizes).
# Set it with the environment variable JAXCONS_NB_SIZE before starting Jupyter.
SIZE = jc.reproduction_size()
print(f"size: {SIZE.name}, jaxcons {jc.__version__}")
"""


def md(text: str):
    return nbformat.v4.new_markdown_cell(textwrap.dedent(text).strip())


def code(text: str):
    return nbformat.v4.new_code_cell(textwrap.dedent(text).strip())


def notebook(cells) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.cells = list(cells)
    nb.metadata = {
        "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
        "language_info": {"name": "python"},
    }
    return nb


NOTEBOOKS: dict[str, list] = {}

# --------------------------------------------------------------------------------------------
NOTEBOOKS["01_quickstart"] = [
    md(
        """
        # jaxcons quick start

        Nodes of a directed graph run the sampled-data consensus iteration
        $x(k+1) = (I - \\tau L(k))\\, x(k)$, where $L(k)$ is the Laplacian of the edges that happen
        to be *on* at step $k$. This notebook walks through the Python API: graphs, random network
        models, sampling schedules, Monte Carlo simulation, the mean-square threshold
        $\\tau_\\dagger$ and the almost-sure picture. Every later notebook reproduces one figure of
        the paper with these pieces.
        """
    ),
    code(SIZE_CELL),
    md(
        """
        ## Graphs

        An edge `(j, i)` means $j \\to i$: node `i` listens to node `j`. The paper's Section 6.1 graph
        has four nodes and the edges $1\\to2, 2\\to3, 3\\to2, 3\\to4$ (0-based below). Assumption (A1)
        of the paper asks for a directed spanning tree; `spanning_tree()` checks it and names the
        nodes no root reaches.
        """
    ),
    code(
        """
        g = jc.paper4()
        print(g.describe())
        print("edges:", g.edges)
        print("in-degrees:", g.in_degree().tolist())
        print(g.spanning_tree().message())
        g.laplacian()
        """
    ),
    md(
        """
        Graphs also come from edge lists, `networkx.DiGraph`s, adjacency matrices, files, and specs
        such as `cycle:N`, `complete:N`, `path:N`, `star:N`, `er:N:P:SEED`. A graph without a
        spanning tree is accepted by the simulator (with a warning) but refused by the analysis.
        """
    ),
    code(
        """
        c5 = jc.from_spec("cycle:5")
        print(c5.describe(), c5.edges)
        broken = jc.Graph(3, [(0, 1)])  # node 2 hears nobody and is heard by nobody
        print(broken.spanning_tree().message())
        """
    ),
    md(
        """
        ## Random network models

        * **i.i.d.** (assumption A2): every edge is on with probability $q$ at every step,
          independently. `q` may be one number, one per edge, or one per node (`q_node`).
        * **Markov** (assumption A4): every edge is its own two-state chain with failure
          probability $p$ (on $\\to$ off) and recovery probability $q$ (off $\\to$ on); its
          stationary on-probability is $q / (p + q)$. With $p + q = 1$ it is the i.i.d. model.

        Models are `equinox` modules: `q` and `p` are array leaves, so `jax.grad` and `jax.vmap`
        see through them.
        """
    ),
    code(
        """
        iid = jc.IIDModel(g, 0.5)
        markov = jc.MarkovModel(g, p=0.6, q=0.9)
        print(iid.describe())
        print(markov.describe())
        print("Markov stationary on-probability:", markov.stationary_on_prob().tolist())
        """
    ),
    md(
        """
        ## Sampling schedules

        A uniform interval $\\tau$, a periodic sequence $\\tau_0, \\tau_1, \\dots$, or Remark 1's
        variant that uses $1 - e^{-\\tau_k}$ in place of $\\tau_k$.
        """
    ),
    code(
        """
        print(jc.Schedule(1.0).describe())
        print(jc.Schedule([0.5, 1.2]).step_sizes(5).tolist())
        print(jc.Schedule(1.0, variant="exp").effective().tolist())
        """
    ),
]

# Sections appended once the corresponding API exists (see the bottom of this file).
EXTRA_QUICKSTART: list = []


def build() -> list[pathlib.Path]:
    written = []
    for name, cells in NOTEBOOKS.items():
        if name == "01_quickstart":
            cells = cells + EXTRA_QUICKSTART
        path = HERE / f"{name}.ipynb"
        nb = notebook(cells)
        for i, cell in enumerate(nb.cells):
            cell.id = f"c{i:02d}"  # stable ids: rebuilding changes nothing that did not change
        nbformat.validate(nb)
        nbformat.write(nb, path)
        written.append(path)
    return written


if __name__ == "__main__":
    for p in build():
        print(p.relative_to(HERE.parent))
