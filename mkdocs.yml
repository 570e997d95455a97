site_name: jaxplan
site_description: Grid-world path planning with DQN and its improvements, fused and compiled in JAX
docs_dir: docs
site_dir: site
strict: true
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - The environment: environment.md
      - Training: training.md
      - The command line: cli.md
      - Experiments: experiments.md
  - Performance: performance.md
  - Design: design.md
  - Decisions: decisions.md
  - Results:
      - results/index.md
      - PQN (2026-12-24): results/2026-12-24-pqn.md
      - The paper comparison (2026-12-22): results/2026-12-22-compare.md
      - The ablation (2026-12-22): results/2026-12-22-ablation.md
      - Quick to trust (2026-12-22): results/2026-12-22-quick-to-trust.md
      - The components' cost (2026-12-22): results/2026-12-22-components.md
      - Generalization (2026-12-18): results/2026-12-18-generalize.md
      - The map suite (2026-12-17): results/2026-12-17-suite.md
      - Benchmarks (2026-12-16 to 18): results/2026-12-18-bench.md
  - API reference: api.md
  - Changelog: changelog.md
  - Contributing: contributing.md
theme:
  name: material
  font: false  # no web fonts: the site builds and reads offline
  features:
    - navigation.sections
    - content.code.copy
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}
markdown_extensions:
  - admonition
  - tables
  - toc: {permalink: true}
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets: {base_path: ["."], check_paths: true}
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_toc_entry: true
            heading_level: 3
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            show_attribute_values: false
