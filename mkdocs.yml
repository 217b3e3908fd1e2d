site_name: ColonTexture
site_description: Seam-free texture coordinates for colon surface meshes from CT colonography
docs_dir: docs
# `mkdocs build` writes here; it is ignored by git (scripts/test builds into a temporary folder)
site_dir: site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

nav:
  - Home: index.md
  - User guide:
      - 3D Slicer: user/slicer.md
      - Scripting (Slicer console, plain Python): user/scripting.md
      - Command line: user/cli.md
      - Outputs and report.json: user/outputs.md
      - Simulator exports: user/exports.md
      - Virtual dissection and markers: user/dissection.md
      - Normal maps: user/normal-maps.md
      - Batch processing (Dask): user/batch.md
      - Parameters: user/parameters.md
  - Explanation:
      - The method, section by section: explanation/method.md
      - Handle repair and map repair: explanation/repairs.md
      - Quality, QC report and accuracy: explanation/quality.md
      - Coordinates and conventions: explanation/conventions.md
      - Design choices: explanation/design-choices.md
      - Known limitations: explanation/limitations.md
  - Performance: performance.md
  - API reference: reference/api.md
  - Development: development.md

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: numpy
            # the library's docstrings use Sphinx roles and free-form sections in places: render them as
            # text rather than fail on them
            docstring_options:
              ignore_init_summary: true
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_symbol_type_heading: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2
            summary: true
