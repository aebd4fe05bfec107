# The documentation site: docs/ and an API reference built from the docstrings (mkdocstrings).
# Build it with `mkdocs build --strict` (tests/test_docs.py does, into a temporary directory).
site_name: lazyq_torch
site_description: A PyTorch tensor engine for lazy (memory-based) Q-learning in robot teams
docs_dir: docs
site_dir: site
theme:
  name: mkdocs
nav:
  - Home: index.md
  - Design: design.md
  - Reproduction: reproduction.md
  - Guarantees: guarantees.md
  - Figures: figures.md
  - Beyond the paper: beyond.md
  - Fidelity: fidelity.md
  - Sweeps: sweeps.md
  - API reference:
      - Overview: api/index.md
      - matchers: api/matchers.md
      - aggregators: api/aggregators.md
      - memory: api/memory.md
      - lazy: api/lazy.md
      - policies: api/policies.md
      - sim: api/sim.md
      - envs: api/envs.md
      - testing: api/testing.md
validation:
  # The pages link to files of the repository outside docs/ (benchmarks/README.md,
  # CHANGELOG.md, results/...), which are not site pages; tests/test_docs.py checks that every
  # such link points to a file that exists. Anchors and everything else stay strict.
  links:
    not_found: info
    anchors: warn
    absolute_links: warn
    unrecognized_links: info
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # Signatures carry the types; docstrings document several arguments on one line.
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: false
            heading_level: 2
