"""Write the notebooks of this folder from the cell sources below (no outputs).

Run `python notebooks/build_notebooks.py` after editing a notebook's cells here; the `.ipynb` files
are generated, committed without outputs, and executed by `tests/test_notebooks.py` at the `tiny`
size (`JAXCONS_NB_SIZE=tiny`). Every notebook checks what it shows with `assert` statements
against an independent truth (the exact second-moment recursion, a closed form, an enumeration of
the edge modes, finite differences), so a notebook that ran but showed something wrong fails.
To see the figures, open a notebook in Jupyter and run it; the size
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

# A few lines every notebook that estimates a moment uses: the guided estimate of E||d(k)||^2
# agrees with the exact value at every step, within 4 standard errors plus the rounding of the
# float32 states (about 6e-8 relative per step; 1e-5 relative covers hundreds of steps). The
# rounding term matters where the guided estimator is nearly exact (its standard error can be
# 1e-10 of the value, on the 3-cycle for instance).
CHECK_CELL = """\
def check_against_exact(res, exact_d2, what=""):
    err = abs(res.mean_d2[1:] - exact_d2[1:])  # steps k >= 1 (k = 0 is exact by construction)
    allowed = 4 * res.se_d2[1:] + 1e-5 * exact_d2[1:]
    print(f"{what}{res.estimator}: |estimate - exact| / allowed is at most "
          f"{(err / allowed).max():.2f} over k = 1..{len(err)}")
    assert (err <= allowed).all(), f"{what}estimate and exact E||d(k)||^2 disagree"
"""

# --------------------------------------------------------------------------------------------
NOTEBOOKS["01_quickstart"] = [
    md(
        """
        # jaxcons quick start

        Nodes of a directed graph run the sampled-data consensus iteration
        $x(k+1) = (I - \\tau L(k))\\, x(k)$, where $L(k)$ is the Laplacian of the edges that happen
        to be *on* at step $k$. We follow the spread $X(k) = \\max_i x_i(k) - \\min_i x_i(k)$ and
        the disagreement vector $d(k) = x(k) - \\bar x(k) \\mathbf 1$. This notebook walks through
        the Python API: graphs, random network models, sampling schedules, Monte Carlo, the
        mean-square threshold $\\tau_\\dagger$ and the almost-sure picture. Each later notebook
        reproduces one figure of the paper with these pieces, and every notebook checks what it
        shows (`assert`) against an independent truth.
        """
    ),
    code(SIZE_CELL),
    md(
        """
        ## Graphs

        An edge `(j, i)` means $j \\to i$: node `i` listens to node `j`. The paper's Section 6.1
        graph has four nodes and the edges $1\\to2, 2\\to3, 3\\to2, 3\\to4$ (0-based below).
        Assumption (A1) of the paper asks for a directed spanning tree; `spanning_tree()` checks
        it and names the nodes no root reaches.
        """
    ),
    code(
        """
        g = jc.paper4()
        print(g.describe())
        print("edges:", g.edges)
        print("in-degrees:", g.in_degree().tolist())
        print(g.spanning_tree().message())
        assert g.edges == ((0, 1), (1, 2), (2, 1), (2, 3))
        assert g.in_degree().tolist() == [0, 2, 1, 1]  # node 1 hears 0 and 2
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
        assert len(c5.edges) == 5
        assert g.spanning_tree().roots == (0,)  # only node 0 reaches every node
        assert not broken.spanning_tree().has_spanning_tree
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
        pi_on = markov.stationary_on_prob()
        print("Markov stationary on-probability:", pi_on.tolist())
        assert abs(float(pi_on[0]) - 0.9 / (0.6 + 0.9)) < 1e-6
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
        import math

        print(jc.Schedule(1.0).describe())
        print(jc.Schedule([0.5, 1.2]).step_sizes(5).tolist())
        print(jc.Schedule(1.0, variant="exp").effective().tolist())
        assert [round(float(t), 6) for t in jc.Schedule([0.5, 1.2]).step_sizes(5)] == [
            0.5, 1.2, 0.5, 1.2, 0.5
        ]
        eff = float(jc.Schedule(1.0, variant="exp").effective()[0])
        assert abs(eff - (1 - math.exp(-1))) < 1e-6
        """
    ),
]

NOTEBOOKS["01_quickstart"] += [
    md(
        """
        ## Exact second moments

        The second moment $E[d(k)d(k)']$ obeys a linear recursion (Proposition 1 of the paper), so
        $E\\|d(k)\\|^2$ is computed exactly, without sampling; since
        $\\|d\\|^2/N \\le X^2 \\le 2\\|d\\|^2$, it brackets $E[X^2(k)]$.
        """
    ),
    code(
        """
        x0 = [5.0, 2.0, 1.0, 1.0]
        K = 10
        ex = jc.exact_second_moments(iid, 1.0, x0, K, return_matrices=False)
        print(f"exact E||d(10)||^2 = {ex.d2[K]:.6g}; bracket for E[X^2(10)]: "
              f"[{ex.X2_lo[K]:.4g}, {ex.X2_hi[K]:.4g}]")
        # k = 0 by hand: d(0) = x0 - mean(x0) = [2.75, -0.25, -1.25, -1.25]
        assert abs(ex.d2[0] - (2.75**2 + 0.25**2 + 2 * 1.25**2)) < 1e-12
        """
    ),
    md(
        """
        ## Monte Carlo: `simulate`

        `simulate` runs many independent paths in chunks (memory does not grow with the number
        of paths) and returns, for every step $k$, the mean and standard error of $X(k)$,
        $X(k)^2$ and $\\|d(k)\\|^2$. Same seed, same numbers, whatever the chunk size.

        Plain Monte Carlo averages real sample paths. Near and above the mean-square threshold
        its average is carried by rare paths and its error bar understates its error; the
        **guided** estimator (importance sampling steered by the exact second-moment recursion,
        see docs/theory/guided.md) keeps its relative error bounded at every step. Its estimate
        of $E\\|d(k)\\|^2$ must agree with the exact value:
        """
    ),
    code(CHECK_CELL),
    code(
        """
        res = jc.simulate(iid, 1.0, x0, paths=SIZE.s61_guided_paths, steps=K, seed=0,
                          estimator="guided", progress=False)
        for k in (0, 5, 10):
            print(f"k={k:2d}  E[X^2] = {res.mean_X2[k]:.4f} +- {res.se_X2[k]:.4f}   "
                  f"(exact bracket [{ex.X2_lo[k]:.4f}, {ex.X2_hi[k]:.4f}])")
        assert res.mean_X2[0] == 16.0  # X(0) = 5 - 1 on every path
        check_against_exact(res, ex.d2)
        """
    ),
    md(
        """
        ## The mean-square threshold

        Mean-square consensus holds iff the spectral radius $\\rho$ of the second-moment
        recursion is below 1, i.e. iff $\\tau < \\tau_\\dagger$ (Theorem 2; at $\\tau_\\dagger$
        itself $\\rho = 1$). `tau_dagger` finds the root of $\\rho(\\tau) = 1$:
        """
    ),
    code(
        """
        td = jc.tau_dagger(iid)
        print(f"tau_dagger = {td.tau:.6f} ({td.method})")
        rho_at = {t: jc.spectral_radius(iid, t).rho for t in (1.0, td.tau, 1.1)}
        print(rho_at)
        assert rho_at[1.0] < 1 < rho_at[1.1] and abs(rho_at[td.tau] - 1) < 1e-8
        print("Markov tilde_tau_dagger:", jc.tau_dagger(markov).tau)
        """
    ),
    md(
        """
        ## The almost-sure picture

        The top Lyapunov exponent $\\lambda(\\tau) = \\lim_k \\frac1k \\log\\|d(k)\\|$ decides
        almost-sure consensus ($\\lambda < 0$) or divergence ($\\lambda > 0$); `classify` puts every
        criterion of the paper, and this estimate, in one table. At $\\tau = 1.2$, above
        $\\tau_\\dagger$, the mean square diverges but almost every path still converges.
        """
    ),
    code(
        """
        lam = jc.lyapunov_exponent(iid, 1.2, paths=SIZE.lyap_paths, steps=SIZE.lyap_steps,
                                   burn_in=SIZE.lyap_burn_in, seed=0)
        print(f"lambda(1.2) = {lam.lyapunov:.4f} +- {lam.se:.4f}")
        assert lam.lyapunov + 4 * lam.se < 0  # almost-sure consensus, 4 standard errors clear
        print(jc.classify(iid, 1.2, paths=SIZE.lyap_paths, steps=SIZE.lyap_steps,
                          burn_in=SIZE.lyap_burn_in).table())
        """
    ),
    md(
        """
        ## Everything at once

        `jc.reproduce(out, size)` (or `jaxcons reproduce --out DIR` on the command line) runs every
        experiment of the following notebooks and writes the figures and a report table.
        """
    ),
]

# --------------------------------------------------------------------------------------------
NOTEBOOKS["02_section61_paper4"] = [
    md(
        """
        # Section 6.1 / Figure 2: mean-square convergence and divergence on the 4-node graph

        The paper's example: `paper4` (edges $1\\to2, 2\\to3, 3\\to2, 3\\to4$), i.i.d. edges with
        $q = 0.5$, $x_0 = [5, 2, 1, 1]$. The paper reports $\\tau_\\dagger \\approx 1.07$ (Theorem
        2) and shows $E[X^2(k)]$ from $10^6$ paths converging at $\\tau = 1$ and diverging at
        $\\tau = 1.14$. We compute $\\tau_\\dagger$, check it against a direct enumeration of the
        $2^4$ edge modes, and estimate $E[X^2(k)]$ with the guided estimator, with plain Monte
        Carlo beside it and the exact bracket $[E\\|d\\|^2/N,\\ 2E\\|d\\|^2]$ from the
        second-moment recursion.
        """
    ),
    code(SIZE_CELL),
    code(
        """
        import itertools

        import matplotlib.pyplot as plt
        import numpy as np

        model = jc.IIDModel(jc.paper4(), 0.5)
        x0 = [5.0, 2.0, 1.0, 1.0]
        td = jc.tau_dagger(model)
        print(f"tau_dagger = {td.tau:.6f}  ({td.method}; the paper: 1.07)")
        for tau in (1.0, 1.07, 1.14):
            print(f"rho({tau}) = {jc.spectral_radius(model, tau).rho:.6f}")
        """
    ),
    md(
        """
        **An independent check.** With i.i.d. edges, $d(k+1) = J W(k) d(k)$ with
        $J = I - \\mathbf 1 \\mathbf 1'/N$ and $W = I - \\tau L$, so
        $\\mathrm{vec}\\,E[d d']$ evolves by $M(\\tau) = E[(JW) \\otimes (JW)]$: an average over
        the 16 edge modes, each with its probability. $\\tau_\\dagger$ is where its spectral
        radius crosses 1.
        """
    ),
    code(
        """
        def rho_by_enumeration(graph, q, tau):
            n = graph.n
            J = np.eye(n) - 1.0 / n
            M = np.zeros((n * n, n * n))
            for on in itertools.product((0, 1), repeat=len(graph.edges)):
                L = np.zeros((n, n))
                for active, (j, i) in zip(on, graph.edges, strict=True):
                    if active:
                        L[i, i] += 1.0
                        L[i, j] -= 1.0
                JW = J @ (np.eye(n) - tau * L)
                prob = np.prod([q if a else 1 - q for a in on])
                M += prob * np.kron(JW, JW)
            return np.abs(np.linalg.eigvals(M)).max()

        for tau in (td.tau - 1e-6, td.tau + 1e-6):
            print(f"rho({tau:.7f}) by enumeration: {rho_by_enumeration(jc.paper4(), 0.5, tau):.9f}")
        assert rho_by_enumeration(jc.paper4(), 0.5, td.tau - 1e-6) < 1
        assert rho_by_enumeration(jc.paper4(), 0.5, td.tau + 1e-6) > 1
        assert rho_by_enumeration(jc.paper4(), 0.5, 1.07) > 1  # the paper's 1.07 already diverges
        """
    ),
    md(
        """
        $\\rho(1.07) > 1$: the paper's "$\\tau \\le 1.07$" is rounded the wrong way, and at
        $\\tau = \\tau_\\dagger$ itself $\\rho = 1$ and $E\\|d\\|^2$ does not tend to 0, so the
        condition is strict: $\\tau < \\tau_\\dagger$.

        Now the estimates: the guided estimator (`SIZE.s61_guided_paths` paths), plain Monte
        Carlo (`SIZE.s61_paths` paths) and the exact bracket.
        """
    ),
    code(CHECK_CELL),
    code(
        """
        K = SIZE.s61_steps
        fig, axes = plt.subplots(2, 1, figsize=(7.5, 7), sharex=True, layout="constrained")
        for ax, tau, colour in zip(axes, (1.0, 1.14), ("tab:blue", "tab:red"), strict=True):
            guided = jc.simulate(model, tau, x0, paths=SIZE.s61_guided_paths, steps=K, seed=0,
                                 estimator="guided", progress=False)
            plain = jc.simulate(model, tau, x0, paths=SIZE.s61_paths, steps=K, seed=0,
                                estimator="plain", progress=False)
            ex = jc.exact_second_moments(model, tau, x0, K, return_matrices=False)
            check_against_exact(guided, ex.d2, f"tau = {tau}: ")
            inside = (guided.mean_X2 >= ex.X2_lo) & (guided.mean_X2 <= ex.X2_hi)
            assert inside.all(), "the guided E[X^2(k)] left the exact bracket"
            out = ~((plain.mean_X2 >= ex.X2_lo) & (plain.mean_X2 <= ex.X2_hi))
            print(f"tau = {tau}: guided E[X^2({K})] = {guided.mean_X2[K]:.4g} "
                  f"+- {guided.se_X2[K]:.2g}, plain {plain.mean_X2[K]:.4g} "
                  f"+- {plain.se_X2[K]:.2g}, exact in [{ex.X2_lo[K]:.4g}, {ex.X2_hi[K]:.4g}]; "
                  + (f"plain leaves the bracket at k = {np.argmax(out)}" if out.any()
                     else "plain stays inside the bracket"))
            ax.fill_between(guided.k, ex.X2_lo, ex.X2_hi, color="0.5", alpha=0.2,
                            label="exact bracket [E||d||^2/N, 2 E||d||^2]")
            ax.plot(guided.k, guided.mean_X2, color=colour, label="guided estimate +- 2 s.e.")
            ax.fill_between(guided.k, guided.mean_X2 - 2 * guided.se_X2,
                            guided.mean_X2 + 2 * guided.se_X2, color=colour, alpha=0.3)
            ax.plot(plain.k, plain.mean_X2, ":", color="k", label="plain Monte Carlo")
            ax.set_yscale("log")
            ax.set_ylabel("E[X(k)^2]")
            rho = jc.spectral_radius(model, tau).rho
            ax.set_title(f"paper4, i.i.d. q = 0.5, x0 = {x0}: tau = {tau}, rho = {rho:.4f}")
            ax.legend(fontsize=8)
        axes[-1].set_xlabel("k")
        plt.show()
        """
    ),
    md(
        """
        At $\\tau = 1$ the estimates sit inside the exact bracket and decay: mean-square consensus
        (Theorem 2, $\\rho < 1$). At $\\tau = 1.14$ the bracket grows like $\\rho^k$ and the guided
        estimate follows it. The plain mean there is heavy-tailed: a few paths carry it, its
        standard error understates its true error, and with growing $k$ it tends to fall below
        the bracket (at the paper's $10^6$ paths it leaves the bracket after about 30 steps,
        `jaxcons reproduce`).
        """
    ),
]

# --------------------------------------------------------------------------------------------
NOTEBOOKS["03_cycles_iid"] = [
    md(
        """
        # Figure 5: $\\tau_\\dagger$ against $N$ for directed cycles, i.i.d. $q = 0.6$

        On the directed cycle $0 \\to 1 \\to \\dots \\to N-1 \\to 0$ with i.i.d. edges
        ($q = 0.6$), the mean-square threshold of Theorem 2 decreases with $N$. jaxcons computes
        it without enumerating the $2^N$ subgraphs: the closed-form $E[W \\otimes W]$ and the
        generalized-eigenvalue form $\\tau_\\dagger = 1/\\rho(A^{-1}B)$ (docs/theory/mean-square.md)
        reach hundreds of nodes. For $N = 3$ the threshold has the closed form $15/13$.
        """
    ),
    code(SIZE_CELL),
    code(
        """
        import time

        import matplotlib.pyplot as plt

        ns = SIZE.cycle_iid_ns
        taus = []
        for n in ns:
            t0 = time.perf_counter()
            taus.append(jc.tau_dagger(jc.IIDModel(jc.cycle(n), 0.6)).tau)
            print(f"N = {n:4d}: tau_dagger = {taus[-1]:.6f}  ({time.perf_counter() - t0:.2f} s)")
        assert abs(taus[0] - 15 / 13) < 1e-7  # the closed form for N = 3 (solver tolerance)
        assert all(a > b for a, b in zip(taus, taus[1:], strict=False))  # decreasing in N
        """
    ),
    md(
        """
        The paper's N = 3 example intervals are $\\tau = 1.1$ and $\\tau = 1.2$. Its caption
        calls them "divergence and convergence respectively"; with
        $\\tau_\\dagger(3) = 15/13 \\approx 1.154$ it is the other way round, as the spectral
        radius and the estimates show.
        """
    ),
    code(CHECK_CELL),
    code(
        """
        model3 = jc.IIDModel(jc.cycle(3), 0.6)
        x0 = [0.0, 1.0, 2.0]
        K = SIZE.cycle_steps
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
        ax.plot(ns, taus, "o-", color="k", label="tau_dagger (i.i.d. q = 0.6)")
        for tau, marker, colour in ((1.1, "s", "tab:red"), (1.2, "o", "tab:blue")):
            rho = jc.spectral_radius(model3, tau).rho
            assert (rho < 1) == (tau < taus[0])
            ax.plot([3], [tau], marker, ms=10, mfc="none", color=colour,
                    label=f"N = 3, tau = {tau}: rho = {rho:.3f}")
            res = jc.simulate(model3, tau, x0, paths=SIZE.cycle_paths, steps=K, seed=1,
                              estimator="guided", progress=False)
            ex = jc.exact_second_moments(model3, tau, x0, K, return_matrices=False)
            check_against_exact(res, ex.d2, f"tau = {tau}: ")
            ax2.plot(res.k, res.mean_X2, color=colour, label=f"tau = {tau}: guided estimate")
            ax2.fill_between(res.k, ex.X2_lo, ex.X2_hi, color=colour, alpha=0.15,
                             label=f"tau = {tau}: exact bracket")
        ax.set_xscale("log")
        ax.set_xlabel("N (nodes of the directed cycle)")
        ax.set_ylabel("mean-square threshold tau_dagger")
        ax.set_title("Directed cycles, i.i.d. q = 0.6")
        ax.legend(fontsize=8)
        ax2.set_yscale("log")
        ax2.set_xlabel("k")
        ax2.set_ylabel("E[X(k)^2]")
        ax2.set_title(f"cycle N = 3, i.i.d. q = 0.6, x0 = {x0}")
        ax2.legend(fontsize=8)
        plt.show()
        """
    ),
]

# --------------------------------------------------------------------------------------------
NOTEBOOKS["04_cycles_markov"] = [
    md(
        """
        # Figure 6: $\\tilde\\tau_\\dagger$ against $N$, directed cycles with Markov edges

        Every edge is a two-state chain with failure probability $p = 0.6$ and recovery
        probability $q = 0.9$. Section 6.2's text says $p = 0.4, q = 0.7$, Figure 6's caption
        $p = 0.6, q = 0.9$; only the caption's values have stationary on-probability
        $q/(p+q) = 0.6$, which the text says matches the i.i.d. $q = 0.6$ of Figure 5, so we use
        them (docs/theory/errata.md). The threshold of Theorem 3 needs the $2^{|E|}$ edge modes:
        exact, but exponential in $N$, so the curve stops earlier than Figure 5's.
        """
    ),
    code(SIZE_CELL),
    code(
        """
        import matplotlib.pyplot as plt

        ns = SIZE.cycle_markov_ns
        markov = [jc.tau_dagger(jc.MarkovModel(jc.cycle(n), 0.6, 0.9)).tau for n in ns]
        iid = [jc.tau_dagger(jc.IIDModel(jc.cycle(n), 0.6)).tau for n in ns]
        for n, a, b in zip(ns, markov, iid, strict=True):
            print(f"N = {n:2d}: Markov {a:.6f}   i.i.d. {b:.6f}")
        """
    ),
    md(
        """
        A check of the engine: with $p + q = 1$ the chain forgets its state at every step and
        must give the i.i.d. threshold with that $q$.
        """
    ),
    code(
        """
        memoryless = jc.tau_dagger(jc.MarkovModel(jc.cycle(3), 0.4, 0.6)).tau
        print("p + q = 1:", memoryless, " i.i.d.:", iid[0], " difference:", memoryless - iid[0])
        assert abs(memoryless - iid[0]) < 1e-7  # two solvers, each to about 1e-8
        """
    ),
    md(
        """
        The N = 3 runs at the paper's $\\tau = 1.0$ and $\\tau = 1.1$: with
        $\\tilde\\tau_\\dagger(3) \\approx 1.0531$ the first converges and the second diverges (the
        caption has the order wrong here too). The guided estimator works for the Markov model
        as well (its proposal uses the mode-dependent recursion); it must agree with the exact
        $E\\|d(k)\\|^2$.
        """
    ),
    code(CHECK_CELL),
    code(
        """
        model3 = jc.MarkovModel(jc.cycle(3), 0.6, 0.9)
        x0 = [0.0, 1.0, 2.0]
        K = SIZE.cycle_steps
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
        ax.plot(ns, markov, "o-", color="k", label="Markov p = 0.6, q = 0.9")
        ax.plot(ns, iid, "s--", color="0.5", label="i.i.d. q = 0.6")
        for tau, colour in ((1.0, "tab:red"), (1.1, "tab:blue")):
            rho = jc.spectral_radius(model3, tau).rho
            assert (rho < 1) == (tau < markov[0])
            ax.plot([3], [tau], "o", mfc="none", ms=10, color=colour,
                    label=f"N = 3, tau = {tau}: rho = {rho:.3f}")
            res = jc.simulate(model3, tau, x0, paths=SIZE.cycle_paths, steps=K, seed=2,
                              estimator="guided", progress=False)
            ex = jc.exact_second_moments(model3, tau, x0, K, return_matrices=False)
            check_against_exact(res, ex.d2, f"tau = {tau}: ")
            ax2.plot(res.k, res.mean_X2, color=colour, label=f"tau = {tau}: guided estimate")
            ax2.fill_between(res.k, ex.X2_lo, ex.X2_hi, color=colour, alpha=0.15,
                             label=f"tau = {tau}: exact bracket")
        ax.set_xlabel("N (nodes of the directed cycle)")
        ax.set_ylabel("mean-square threshold")
        ax.set_title("Directed cycles: Markov p = 0.6, q = 0.9 and i.i.d. q = 0.6")
        ax.legend(fontsize=8)
        ax2.set_yscale("log")
        ax2.set_xlabel("k")
        ax2.set_ylabel("E[X(k)^2]")
        ax2.set_title(f"cycle N = 3, Markov p = 0.6, q = 0.9, x0 = {x0}")
        ax2.legend(fontsize=8)
        plt.show()
        """
    ),
]

# --------------------------------------------------------------------------------------------
NOTEBOOKS["05_almost_sure"] = [
    md(
        """
        # Beyond the paper: the almost-sure boundary

        The paper certifies almost-sure consensus for $\\tau < \\tau_\\dagger$ and almost-sure
        divergence for $\\tau > \\tau_{natural}$ (Theorem 5). But $\\tau_{natural}$ is infinite for
        every graph with $N \\ge 3$ (docs/theory/almost-sure.md), so the paper leaves the whole
        range above $\\tau_\\dagger$ open. The sharp boundary is $\\tau_{as}$, where the top
        Lyapunov exponent $\\lambda(\\tau)$ changes sign. By Jensen, $2\\lambda \\le \\log\\rho$,
        so $\\tau_{as} \\ge \\tau_\\dagger$; in between, $E[X^2]$ diverges while almost every path
        converges.
        """
    ),
    code(SIZE_CELL),
    code(
        """
        import matplotlib.pyplot as plt
        import numpy as np

        model = jc.IIDModel(jc.paper4(), 0.5)
        b = jc.almost_sure_bounds(model)
        for bound in (b.tau_lemma1, b.tau_indegree, b.tau_flat, b.tau_natural):
            print(f"{bound.name:13s} = {bound.value:.6g}   {bound.reason or bound.method}")
        assert abs(b.tau_lemma1.value - 1 / 3) < 1e-12  # 1/(N-1), N = 4
        assert b.tau_indegree.value == 0.5  # 1/max in-degree (node 1 hears two nodes)
        assert b.tau_natural.value == float("inf")
        """
    ),
    code(
        """
        taus = np.linspace(0.5, 2.5, SIZE.lyap_taus)
        scan = jc.lyapunov_scan(model, taus, paths=SIZE.lyap_paths, steps=SIZE.lyap_steps,
                                burn_in=SIZE.lyap_burn_in, seed=0)
        tas = jc.tau_as(model, paths=SIZE.lyap_paths, steps=SIZE.lyap_steps,
                        burn_in=SIZE.lyap_burn_in, seed=1, grid=len(taus), levels=1)
        td = jc.tau_dagger(model).tau
        print(f"tau_dagger = {td:.5f}, tau_as = {tas.tau_as:.4f} "
              f"[{tas.tau_as_lo:.4f}, {tas.tau_as_hi:.4f}]")
        half_log_rho = np.array([0.5 * np.log(jc.spectral_radius(model, t).rho) for t in taus])
        # Jensen: lambda <= (1/2) log rho at every tau, within 4 standard errors
        fin = np.isfinite(scan.lyapunov)
        assert np.all(scan.lyapunov[fin] <= half_log_rho[fin] + 4 * scan.se[fin])
        assert td < tas.tau_as_lo <= tas.tau_as <= tas.tau_as_hi
        plt.figure(figsize=(7, 4), layout="constrained")
        plt.errorbar(scan.taus, scan.lyapunov, yerr=2 * scan.se, fmt="o-",
                     label="lambda(tau) +- 2 s.e.")
        plt.plot(taus, half_log_rho, "--", label="(1/2) log rho(tau)  (Jensen bound)")
        plt.axvspan(td, tas.tau_as, alpha=0.2, color="tab:orange",
                    label="E[X^2] diverges, a.s. consensus")
        plt.axhline(0, color="k", lw=0.8)
        plt.xlabel("tau")
        plt.ylabel("top Lyapunov exponent lambda per step")
        plt.title("paper4, i.i.d. q = 0.5: the almost-sure boundary")
        plt.legend(fontsize=8)
        plt.show()
        """
    ),
    md(
        """
        Inside the band, take the midpoint and look at the paths themselves (plain Monte Carlo:
        real sample paths): the exact $E[X^2]$ grows like $\\rho^k$, yet the bulk
        of the distribution of $X(k)$ moves down at rate $\\lambda$. The mean is carried by rarer
        and rarer paths.
        """
    ),
    code(
        """
        tau = 0.5 * (td + tas.tau_as)
        K = SIZE.band_steps
        res = jc.simulate(model, tau, [5.0, 2.0, 1.0, 1.0], paths=SIZE.band_paths, steps=K,
                          seed=2, keep_paths=min(1024, SIZE.band_paths), estimator="plain",
                          progress=False)
        X = res.trajectories.max(axis=1) - res.trajectories.min(axis=1)
        ex = jc.exact_second_moments(model, tau, [5.0, 2.0, 1.0, 1.0], K, return_matrices=False)
        rho = jc.spectral_radius(model, tau).rho
        print(f"tau = {tau:.4f}: rho = {rho:.4f}; median X^2({K}) = {np.median(X[K] ** 2):.3g}, "
              f"exact E[X^2({K})] >= {ex.X2_lo[K]:.3g}")
        assert rho > 1 and np.median(X[K] ** 2) < np.median(X[0] ** 2) < ex.X2_lo[K]
        plt.figure(figsize=(7, 4), layout="constrained")
        for k in (K // 4, K // 2, K):
            plt.hist(np.log10(X[k][X[k] > 0]), bins=40, alpha=0.5, label=f"k = {k}")
        plt.xlabel("log10 X(k)")
        plt.ylabel("paths")
        plt.title(f"paper4, i.i.d. q = 0.5, tau = {tau:.4f}: X(k) over {X.shape[1]} paths")
        plt.legend()
        plt.show()
        """
    ),
    md("The paper's summary table, made executable: every criterion with its numbers."),
    code(
        """
        for t in (0.4, 1.0, tau, 2.0):
            c = jc.classify(model, t, paths=SIZE.lyap_paths, steps=SIZE.lyap_steps,
                            burn_in=SIZE.lyap_burn_in)
            print(c.table(), end="\\n\\n")
        """
    ),
]

# --------------------------------------------------------------------------------------------
NOTEBOOKS["06_design"] = [
    md(
        """
        # Design: where to spend reliability

        $\\tau_\\dagger$ is differentiable in the edge probabilities: jaxcons differentiates the
        root of $\\rho(\\tau, q) = 1$ implicitly, with the left and right Perron eigenvectors
        (docs/theory/mean-square.md). So we can ask: with a budget $\\sum_e q_e = B$, which
        allocation maximizes the mean-square threshold? On `paper4` with $B = 2$ (the uniform
        $q = 0.5$ of Section 6.1), an `optax` optimizer answers.
        """
    ),
    code(SIZE_CELL),
    code(
        """
        import jax
        import matplotlib.pyplot as plt
        import numpy as np
        import optax

        jax.config.update("jax_enable_x64", True)  # the derivatives need float64
        g = jc.paper4()
        uniform = jc.IIDModel(g, 0.5)
        grad = jax.grad(lambda q: jc.tau_dagger_value(jc.IIDModel(g, q)))(np.full(4, 0.5))
        grad = np.asarray(grad)
        print("d tau_dagger / d q_e at q = 0.5:", dict(zip(g.edges, np.round(grad, 4),
                                                            strict=True)))
        # against central finite differences of the threshold itself
        h = 1e-5
        fd = [(jc.tau_dagger(jc.IIDModel(g, 0.5 + h * e)).tau
               - jc.tau_dagger(jc.IIDModel(g, 0.5 - h * e)).tau) / (2 * h) for e in np.eye(4)]
        print("finite differences:            ", np.round(fd, 4))
        np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6)
        """
    ),
    md(
        """
        The gradient already says it: make the feedback edge $2 \\to 1$ less reliable and the
        others more. The optimizer follows it on the capped simplex.
        """
    ),
    code(
        """
        des = jc.design_reliabilities(uniform, 2.0, steps=SIZE.design_steps,
                                      optimizer=optax.adam(0.05))
        print(f"tau_dagger: uniform {des.tau_dagger_uniform:.5f} -> designed {des.tau_dagger:.5f}"
              f" ({100 * des.relative_gain:+.2f} %)")
        print("q_e:", dict(zip(g.edges, np.round(des.values, 3), strict=True)))
        check = jc.tau_dagger(jc.IIDModel(g, des.values)).tau
        print("recomputed from the designed model:", check)
        assert abs(check - des.tau_dagger) < 1e-9 and abs(des.values.sum() - 2.0) < 1e-9
        # a brute-force look over the budget set (every q_e in 0.25, 0.5, 0.75, 1 with sum 2):
        # the design must be at least as good as the best of these allocations
        grid = [q for q in np.ndindex(5, 5, 5, 5) if sum(q) == 8 and min(q) > 0]
        best = max(jc.tau_dagger(jc.IIDModel(g, 0.25 * np.array(q, float))).tau for q in grid)
        print(f"best on the grid: {best:.5f}")
        assert des.tau_dagger >= best - 1e-9
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.5), layout="constrained")
        e = np.arange(4)
        ax.bar(e - 0.2, des.uniform, 0.4, label="uniform")
        ax.bar(e + 0.2, des.values, 0.4, label="designed")
        ax.set_xticks(e, [f"{a}->{b}" for a, b in g.edges])
        ax.set_xlabel("edge j -> i")
        ax.set_ylabel("reliability q_e")
        ax.set_title("paper4, i.i.d.: allocation under sum q_e = 2")
        ax.legend()
        ax2.plot(des.history)
        ax2.set_xlabel("optimizer step")
        ax2.set_ylabel("tau_dagger")
        ax2.set_title("tau_dagger during the optimization")
        plt.show()
        """
    ),
    md(
        """
        The optimizer drives the feedback edge $2 \\to 1$ towards $q = 0$: without it the graph is
        the path $0 \\to 1 \\to 2 \\to 3$, one in-edge per node, and its threshold tends to 2
        (at $\\tau = 2$ an active edge reflects $x_i$ about $x_j$, which keeps $|x_i - x_j|$).
        """
    ),
]


def build() -> list[pathlib.Path]:
    written = []
    for name, cells in NOTEBOOKS.items():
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
