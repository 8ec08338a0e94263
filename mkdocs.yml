site_name: Flame Tomography
site_description: Light-transport camera models and flame tomography for single-lens and plenoptic cameras
docs_dir: docs
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight

# docs/reference/scene.md and cli.md are written from the schema table and the parsers before
# every build, so they always describe the code being built
hooks:
  - tools/gen_reference.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [build/docs-path]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            members_order: source
            merge_init_into_class: true

exclude_docs: |
  *.json

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Blender guide: blender.md
  - Scene files: scene-files.md
  - The model: model.md
  - Reconstruction:
      - Reconstructing a flame: reconstructing.md
      - The maths: reconstruction.md
  - Calibration: calibration.md
  - Designing a set-up: design.md
  - Sequences: sequences.md
  - When things go wrong: errors.md
  - Accuracy: accuracy.md
  - Benchmarks: benchmarks.md
  - Reference:
      - Scene-file keys: reference/scene.md
      - Command line: reference/cli.md
      - Python API: api.md
  - Development: development.md

# a link to a missing page or a missing heading fails the strict build
validation:
  links:
    anchors: warn
