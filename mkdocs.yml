site_name: quadjax
site_description: A JAX-vectorised, differentiable quadrotor simulator (Yacef et al. 2016)
repo_name: quadjax
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Modelling decisions: modelling.md
  - Architecture: architecture.md
  - Results: results.md
  - Vehicles and paths: vehicles.md
  - Performance: performance.md
  - Robustness: robustness.md
  - Reliability: reliability.md
  - API reference:
      - The package: api/quadjax.md
      - Simulation: api/simulation.md
      - Sweeps: api/sweeps.md
      - Tuning: api/tuning.md
      - Robustness: api/robustness.md
      - Controllers: api/controllers.md
markdown_extensions:
  - tables
  - attr_list
  - admonition
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
# pages link to files of the repository outside docs/ (benchmark results, figures): those
# links are reported, not failed on
validation:
  links:
    not_found: info
    unrecognized_links: info
    anchors: info
