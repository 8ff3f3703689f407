site_name: koi-sb3
site_description: KOI (key-state guided online imitation, CoRL 2024) for Stable-Baselines3 and gymnasium
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
nav:
  - Getting started: index.md
  - The method: concepts.md
  - Training and diagnostics: training.md
  - Command line: cli.md
  - VLM key states: vlm.md
  - Suites and any env: suites.md
  - Pixels: pixels.md
  - Sweeps on Ray: sweeps.md
  - Results: results.md
  - Design decisions: design.md
  - API reference: api.md
  - Changelog: changelog.md
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            members_order: source
