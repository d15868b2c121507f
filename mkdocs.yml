# The documentation site: `pip install -e '.[docs]'`, then `mkdocs serve` (or `mkdocs build --strict`,
# as CI does: every warning, griffe's on the docstrings included, is an error).
site_name: tentacle
site_description: Simulate, fit and deploy multi-segment soft pneumatic tentacles, in JAX.
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            # Griffe reads the sources (no import); the faces' `__all__` lists the public names.
            docstring_style: google
            docstring_options:
              # The docstrings give types in prose (shapes, units) and group names
              # ("x_m, v_m: ..."): neither is a defect.
              warn_missing_types: false
              warn_unknown_params: false
            extensions:
              - griffe_sphinx        # `#:` comments above constants are their docstrings
            show_root_heading: true
            show_root_full_path: true
            heading_level: 1
            members_order: source
            group_by_category: true
            show_source: false
            show_if_no_docstring: true
            filters: ["!^_"]
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Examples: examples.md
  - Comparing the laws: compare.md
  - Commands: commands.md
  - Tuning gains: tuning.md
  - API reference:
      - segment: api/segment.md
      - segment.sysid: api/segment.sysid.md
      - segment.embedded: api/segment.embedded.md
      - segment.firmware: api/segment.firmware.md
      - sims: api/sims.md
      - transport: api/transport.md
      - tentacle: api/tentacle.md
      - tentacle.deploy: api/tentacle.deploy.md
      - tentacle.bench: api/tentacle.bench.md
      - tentacle.viz: api/tentacle.viz.md
      - tentacle.cli: api/tentacle.cli.md
  - Protocol: protocol.md
  - Firmware: firmware.md
  - Benchmarks: benchmarks.md
