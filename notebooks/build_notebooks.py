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

NOTEBOOKS["01_quickstart"] += [
    md(
        """
        ## Monte Carlo: `simulate`

        `simulate` runs many independent paths in chunks (memory does not grow with the number
        of paths) and returns, for every step $k$, the mean and standard error of $X(k)$,
        $X(k)^2$ and $\\|d(k)\\|^2$, where $X = \\max_i x_i - \\min_i x_i$ and $d = Jx$ is the
        disagreement vector. Same seed, same numbers, whatever the chunk size.
        """
    ),
    code(
        """
        res = jc.simulate(iid, 1.0, [5.0, 2.0, 1.0, 1.0], paths=SIZE.s61_paths, steps=10,
                          seed=0, progress=False)
        for k in (0, 5, 10):
            print(f"k={k:2d}  E[X^2] = {res.mean_X2[k]:.4f} +- {res.se_X2[k]:.4f}")
        print(res.warnings)
        """
    ),
    md(
        """
        ## Exact second moments and the mean-square threshold

        The second moment $E[d(k)d(k)']$ obeys a linear recursion (Proposition 1), so
        $E\\|d(k)\\|^2$ is computed exactly, no sampling; since
        $\\|d\\|^2/N \\le X^2 \\le 2\\|d\\|^2$ it brackets $E[X^2(k)]$. Mean-square consensus holds
        iff the spectral radius $\\rho$ of the recursion is below 1, i.e. iff
        $\\tau < \\tau_\\dagger$ (Theorem 2).
        """
    ),
    code(
        """
        ex = jc.exact_second_moments(iid, 1.0, [5.0, 2.0, 1.0, 1.0], 10, return_matrices=False)
        print("exact bracket for E[X^2(10)]:", ex.X2_lo[10], ex.X2_hi[10])
        td = jc.tau_dagger(iid)
        print(f"tau_dagger = {td.tau:.6f} ({td.method})")
        print("rho at tau = 1.0 :", jc.spectral_radius(iid, 1.0).rho)
        print("Markov tilde_tau_dagger:", jc.tau_dagger(markov).tau)
        """
    ),
    md(
        """
        ## The almost-sure picture

        The top Lyapunov exponent $\\lambda(\\tau) = \\lim_k \\frac1k \\log\\|d(k)\\|$ decides
        almost-sure consensus ($\\lambda < 0$) or divergence ($\\lambda > 0$); `classify` puts every
        criterion of the paper, and this estimate, in one table.
        """
    ),
    code(
        """
        lam = jc.lyapunov_exponent(iid, 1.2, paths=SIZE.lyap_paths, steps=SIZE.lyap_steps,
                                   burn_in=SIZE.lyap_burn_in, seed=0)
        print(f"lambda(1.2) = {lam.lyapunov:.4f} +- {lam.se:.4f}")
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
        $\\tau = 1.14$. We compute $\\tau_\\dagger$ exactly, simulate both, and overlay the exact
        bracket $[E\\|d\\|^2/N,\\ 2E\\|d\\|^2]$ from the second-moment recursion.
        """
    ),
    code(SIZE_CELL),
    code(
        """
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
        $\\rho(1.07) > 1$: the paper's "$\\tau \\le 1.07$" is rounded the wrong way, and at
        $\\tau = \\tau_\\dagger$ itself $\\rho = 1$ and $E\\|d\\|^2$ does not tend to 0, so the
        condition is strict: $\\tau < \\tau_\\dagger$.

        Now the Monte Carlo estimate (`SIZE.s61_paths` paths) and the exact bracket.
        """
    ),
    code(
        """
        K = SIZE.s61_steps
        fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
        for ax, tau, colour in zip(axes, (1.0, 1.14), ("tab:blue", "tab:red"), strict=True):
            res = jc.simulate(model, tau, x0, paths=SIZE.s61_paths, steps=K, seed=0,
                              progress=False)
            ex = jc.exact_second_moments(model, tau, x0, K, return_matrices=False)
            ax.fill_between(res.k, ex.X2_lo, ex.X2_hi, color="0.5", alpha=0.2,
                            label="exact bracket")
            ax.plot(res.k, res.mean_X2, color=colour, label="Monte Carlo E[X^2(k)]")
            ax.fill_between(res.k, np.maximum(res.mean_X2 - 2 * res.se_X2, 1e-3),
                            res.mean_X2 + 2 * res.se_X2, color=colour, alpha=0.3)
            ax.set_yscale("log")
            ax.set_title(f"tau = {tau}: rho = {jc.spectral_radius(model, tau).rho:.4f}")
            ax.legend()
            print(f"tau = {tau}: E[X^2({K})] = {res.mean_X2[K]:.4g} +- {res.se_X2[K]:.2g}, "
                  f"exact in [{ex.X2_lo[K]:.4g}, {ex.X2_hi[K]:.4g}]")
        axes[-1].set_xlabel("k")
        plt.show()
        """
    ),
    md(
        """
        At $\\tau = 1$ the estimate sits inside the exact bracket and decays: mean-square consensus
        (Theorem 2, $\\rho < 1$). At $\\tau = 1.14$ the bracket grows like $\\rho^k$. The Monte
        Carlo mean there is heavy-tailed: a few paths carry it, its standard error understates the
        true error, and with few paths it tends to fall below the bracket. The exact bracket, not
        the simulation, is the reliable reference above $\\tau_\\dagger$.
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
        generalized-eigenvalue form $\\tau_\\dagger = 1/\\rho(A^{-1}B)$ (see MATH.md) reach
        hundreds of nodes.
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
        print("N = 3 against MATH.md's 15/13:", taus[0] - 15 / 13)
        """
    ),
    md(
        """
        The paper's N = 3 example intervals are $\\tau = 1.1$ and $\\tau = 1.2$. Its caption
        calls them "divergence and convergence respectively"; with
        $\\tau_\\dagger(3) = 15/13 \\approx 1.154$ it is the other way round, as the spectral
        radius and the simulation show.
        """
    ),
    code(
        """
        model3 = jc.IIDModel(jc.cycle(3), 0.6)
        x0 = [0.0, 1.0, 2.0]
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
        ax.plot(ns, taus, "o-", color="k", label="tau_dagger")
        for tau, marker in ((1.1, "s"), (1.2, "o")):
            rho = jc.spectral_radius(model3, tau).rho
            ax.plot([3], [tau], marker, ms=10, mfc="none", label=f"tau = {tau}: rho = {rho:.3f}")
            res = jc.simulate(model3, tau, x0, paths=SIZE.cycle_paths, steps=SIZE.cycle_steps,
                              seed=1, progress=False)
            ex = jc.exact_second_moments(model3, tau, x0, SIZE.cycle_steps,
                                         return_matrices=False)
            ax2.plot(res.k, res.mean_X2, label=f"tau = {tau} (Monte Carlo)")
            ax2.fill_between(res.k, ex.X2_lo, ex.X2_hi, alpha=0.2, label=f"tau = {tau} (exact)")
        ax.set_xscale("log")
        ax.set_xlabel("N")
        ax.set_ylabel("tau_dagger")
        ax.legend()
        ax2.set_yscale("log")
        ax2.set_xlabel("k")
        ax2.set_ylabel("E[X^2(k)]")
        ax2.legend()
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
        them (MATH.md). The threshold of Theorem 3 needs the $2^{|E|}$ edge modes: exact, but
        exponential in $N$, so the curve stops earlier than Figure 5's.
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
        """
    ),
    md(
        """
        The N = 3 runs at the paper's $\\tau = 1.0$ and $\\tau = 1.1$: with
        $\\tilde\\tau_\\dagger(3) \\approx 1.0531$ the first converges and the second diverges (the
        caption has the order wrong here too).
        """
    ),
    code(
        """
        model3 = jc.MarkovModel(jc.cycle(3), 0.6, 0.9)
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
        ax.plot(ns, markov, "o-", color="k", label="Markov p = 0.6, q = 0.9")
        ax.plot(ns, iid, "s--", color="0.5", label="i.i.d. q = 0.6")
        for tau in (1.0, 1.1):
            rho = jc.spectral_radius(model3, tau).rho
            ax.plot([3], [tau], "o", mfc="none", ms=10, label=f"tau = {tau}: rho = {rho:.3f}")
            res = jc.simulate(model3, tau, [0.0, 1.0, 2.0], paths=SIZE.cycle_paths,
                              steps=SIZE.cycle_steps, seed=2, progress=False)
            ax2.plot(res.k, res.mean_X2, label=f"tau = {tau}")
        ax.set_xlabel("N")
        ax.set_ylabel("mean-square threshold")
        ax.legend()
        ax2.set_yscale("log")
        ax2.set_xlabel("k")
        ax2.set_ylabel("E[X^2(k)] (Monte Carlo)")
        ax2.legend()
        plt.show()
        """
    ),
]

# --------------------------------------------------------------------------------------------
NOTEBOOKS["05_almost_sure"] = [
    md(
        """
        # Beyond the paper: the almost-sure boundary

        The paper certifies almost-sure consensus for $\\tau \\le \\tau_\\dagger$ and almost-sure
        divergence for $\\tau > \\tau_{natural}$ (Theorem 5). But $\\tau_{natural}$ is infinite for
        every graph with $N \\ge 3$ (MATH.md), so the paper leaves the whole range above
        $\\tau_\\dagger$ open. The sharp boundary is $\\tau_{as}$, where the top Lyapunov exponent
        $\\lambda(\\tau)$ changes sign. By Jensen, $2\\lambda \\le \\log\\rho$, so
        $\\tau_{as} \\ge \\tau_\\dagger$; in between, $E[X^2]$ diverges while almost every path
        converges.
        """
    ),
    code(SIZE_CELL),
    code(
        """
        import matplotlib.pyplot as plt
        import numpy as np

        model = jc.IIDModel(jc.paper4(), 0.5)
        b = jc.as_bounds(model)
        for bound in (b.tau_lemma1, b.tau_indegree, b.tau_flat, b.tau_natural):
            print(f"{bound.name:13s} = {bound.value:.6g}   {bound.reason or bound.method}")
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
        half_log_rho = [0.5 * np.log(jc.spectral_radius(model, t).rho) for t in taus]
        plt.errorbar(scan.taus, scan.lyapunov, yerr=2 * scan.se, fmt="o-", label="lambda(tau)")
        plt.plot(taus, half_log_rho, "--", label="(1/2) log rho(tau)  (Jensen bound)")
        plt.axvspan(td, tas.tau_as, alpha=0.2, color="tab:orange",
                    label="E[X^2] diverges, a.s. consensus")
        plt.axhline(0, color="k", lw=0.8)
        plt.xlabel("tau")
        plt.legend()
        plt.show()
        """
    ),
    md(
        """
        Inside the band, take the midpoint and look at the paths themselves: the exact $E[X^2]$
        grows like $\\rho^k$, yet the bulk of the distribution of $X(k)$ moves down at rate
        $\\lambda$. The mean is carried by rarer and rarer paths.
        """
    ),
    code(
        """
        tau = 0.5 * (td + tas.tau_as)
        K = SIZE.band_steps
        res = jc.simulate(model, tau, [5.0, 2.0, 1.0, 1.0], paths=SIZE.band_paths, steps=K,
                          seed=2, keep_paths=min(1024, SIZE.band_paths), progress=False)
        X = res.trajectories.max(axis=1) - res.trajectories.min(axis=1)
        ex = jc.exact_second_moments(model, tau, [5.0, 2.0, 1.0, 1.0], K, return_matrices=False)
        print(f"tau = {tau:.4f}: rho = {jc.spectral_radius(model, tau).rho:.4f}; "
              f"median X^2({K}) = {np.median(X[K] ** 2):.3g}, "
              f"exact E[X^2({K})] >= {ex.X2_lo[K]:.3g}")
        for k in (K // 4, K // 2, K):
            plt.hist(np.log10(X[k][X[k] > 0]), bins=40, alpha=0.5, label=f"k = {k}")
        plt.xlabel("log10 X(k)")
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
        (MATH.md, "Differentiable thresholds"). So we can ask: with a budget
        $\\sum_e q_e = B$, which allocation maximizes the mean-square threshold? On `paper4` with
        $B = 2$ (the uniform $q = 0.5$ of Section 6.1), an `optax` optimizer answers.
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
        print("d tau_dagger / d q_e at q = 0.5:", dict(zip(g.edges, np.round(grad, 4),
                                                            strict=True)))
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
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.5))
        e = np.arange(4)
        ax.bar(e - 0.2, des.uniform, 0.4, label="uniform")
        ax.bar(e + 0.2, des.values, 0.4, label="designed")
        ax.set_xticks(e, [f"{a}->{b}" for a, b in g.edges])
        ax.legend()
        ax2.plot(des.history)
        ax2.set_xlabel("optimizer step")
        ax2.set_ylabel("tau_dagger")
        plt.show()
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
