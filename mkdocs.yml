site_name: safefilter
site_description: Safety filters on CasADi, compiled to C, with proofs, gymnasium environments and safe RL
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
nav:
  - Home: index.md
  - Guide:
      - Filters: filters.md
      - Compiled to C: compiled.md
      - The environment: environment.md
      - Proofs and properties: verify.md
      - Experiments: experiments.md
      - Bad input: errors.md
  - Reference:
      - The paper's constants: reference-setup.md
      - Design: design.md
      - API: api.md
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: false
            heading_level: 3
            members_order: source
            filters: ["!^_"]
validation:
  links:
    not_found: warn
    anchors: warn
