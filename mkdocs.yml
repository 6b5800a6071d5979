# The documentation site: `mkdocs build --strict` (warnings are errors; tests/test_docs.py runs it).
# Install the tools with `pip install -e '.[docs]'`.
site_name: jaxlns
site_description: Trajectory planning through unions of convex safe regions
docs_dir: docs
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - The contract (SPEC): spec.md
  - The model: model.md
  - Three dimensions: 3d.md
  - Your own map: maps.md
  - Compared with other planners: peers.md
  - The planners: planners.md
  - The batched QP: batched-qp.md
  - The MIQP: miqp.md
  - Bounds and proofs: bounds.md
  - Learned policies: policies.md
  - Many problems at once: batch.md
  - Reliability: reliability.md
  - Testing: testing.md
  - Reproducing the report: reproducing.md
  - The command line: cli.md
  - API reference: api.md
  - Architecture: architecture.md
not_in_nav: |
  /report-quick/report.md
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            members_order: source
            filters: ["!^_"]
            separate_signature: true
            show_signature_annotations: true
            heading_level: 3
            show_if_no_docstring: true
