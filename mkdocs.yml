# The documentation site: `pip install '.[docs]'`, then `mkdocs build --strict` (tests/test_docs.py) or
# `mkdocs serve`. Why MkDocs: docs/index.md, "Building this site".
site_name: rdlmpc
site_description: Robust distributed Lasso-MPC over Zenoh, recorded to MCAP
docs_dir: docs
strict: true
exclude_docs: |
  _api/
nav:
  - Home: index.md
  - Tutorials:
      - Your own system: tutorials/own-system.md
      - A recording in a notebook: tutorials/notebook.md
      - Two machines: tutorials/two-machines.md
      - Many machines: tutorials/many-machines.md
      - Foxglove: tutorials/foxglove.md
  - How-to guides: howto.md
  - Reference:
      - Configuration: config.md
      - System file: system-file.md
      - Commands: cli.md
      - Python API: api.md
      - Recordings: recordings.md
      - Foxglove details: foxglove/README.md
  - Explanation:
      - Modelling: modelling.md
      - Reliability: reliability.md
      - Performance: performance.md
      - Cases: cases.md
      - The runtime: runtime.md
  - Results:
      - At a glance: results/index.md
      - The chain: results/results.md
      - Robustness: results/robustness.md
      - Scale: results/scale.md
      - Plug and play: results/pnp.md
markdown_extensions:
  - tables
  - toc:
      permalink: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          # the package's folders as `rdlmpc.*` for a static reader (pyproject.toml maps them)
          paths: [docs/_api]
          options:
            docstring_style: numpy
            show_source: false
            show_root_heading: true
            heading_level: 3
