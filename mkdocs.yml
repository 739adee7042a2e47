site_name: jaxcons
site_description: Monte Carlo and analysis of sampled-data consensus over random networks, in JAX
repo_url: https://github.com/jaxcons/jaxcons
repo_name: jaxcons/jaxcons
edit_uri: ""
copyright: Apache-2.0 licensed

docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  gen_benchmarks.py

hooks:
  - docs/gen_benchmarks.py

theme:
  name: material
  font: false  # system fonts: the built site loads nothing from the network
  features:
    - navigation.sections
    - navigation.top
    - toc.follow
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo
      accent: indigo
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      primary: indigo
      accent: indigo
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - footnotes
  - tables
  - toc:
      permalink: "¤"
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: null
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: false
            separate_signature: true
            line_length: 88  # signatures are formatted (by ruff, a docs dependency) to this width
            members_order: source
            heading_level: 3
            filters: ["!^_"]
            show_if_no_docstring: false

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - User guide:
      - Simulate and read the results: guide/simulate.md
      - Estimators and the self-check: guide/estimators.md
      - Thresholds and gradients: guide/thresholds.md
      - Almost-sure analysis: guide/almost-sure.md
      - Design of reliabilities and weights: guide/design.md
      - Reproducing the paper: guide/reproduce.md
      - Large networks: guide/large-networks.md
      - Scale out: guide/scale-out.md
      - Numerics and JAX settings: guide/numerics.md
      - Command line: guide/cli.md
  - Theory:
      - Model and notation: theory/model.md
      - Mean-square analysis: theory/mean-square.md
      - Guided importance sampling: theory/guided.md
      - Almost-sure analysis: theory/almost-sure.md
      - Errata of the paper: theory/errata.md
  - Benchmarks: benchmarks.md
  - API reference:
      - Graphs, models, schedules: api/models.md
      - Simulation: api/simulation.md
      - Mean-square analysis: api/mean-square.md
      - Almost-sure analysis: api/almost-sure.md
      - Design: api/design.md
      - Reproduction: api/reproduce.md
      - Distributed runs: api/distributed.md
      - Errors: api/errors.md
      - Extending: api/extend.md
      - Other: api/other.md
  - Citing: citing.md
  - Changelog: changelog.md
