site_name: o3dtrack
site_description: Track a robot arm's joint angles from RGB-D cameras, built on Open3D
docs_dir: docs
site_dir: site
strict: true
# the griffe extension the API pages load (docs/griffe_roles.py) is no page
exclude_docs: |
  *.py
  __pycache__/

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.highlight
    - toc.follow
  palette:
    - scheme: default
      primary: indigo
      accent: indigo

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - Your own rig: own-rig.md
      - From Python: python.md
      - How it works: how-it-works.md
      - The arm model: arm.md
      - Bad input and long runs: reliability.md
  - Reference:
      - Command line: cli.md
      - File formats: formats.md
      - Python API:
          - api/index.md
          - o3dtrack.arm: api/arm.md
          - o3dtrack.io: api/io.md
          - o3dtrack.sim: api/sim.md
          - o3dtrack.rig: api/rig.md
          - o3dtrack.vision: api/vision.md
          - o3dtrack.estimators: api/estimators.md
          - o3dtrack.tracking: api/tracking.md
          - o3dtrack.report: api/report.md
          - o3dtrack.experiments: api/experiments.md
  - Results:
      - results/index.md
      - results/accuracy.md
      - results/calibration.md
      - results/held-out.md
      - results/monitor.md
      - results/speed.md
  - Development:
      - Architecture: architecture.md
      - Contributing: contributing.md

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - mkdocs-click

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/griffe_roles.py:SphinxRoles
            docstring_style: numpy
            docstring_section_style: list
            members_order: source
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_root_toc_entry: true
            heading_level: 2
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: false
            separate_signature: true
            merge_init_into_class: true
            show_if_no_docstring: false
            show_submodules: false
            filters: ["!^_"]

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
