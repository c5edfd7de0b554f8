site_name: numpyro_shapes
site_description: >-
  Galaxy shapes and cosmic shear with NumPyro: pixel-exact likelihoods, MLE/MAP,
  analytic noise-bias correction (Hall & Taylor).
docs_dir: docs
strict: true
exclude_docs: |
  reproduce/claims.md

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

watch:
  - numpyro_shapes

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
            members_order: source
            show_signature_annotations: true
            separate_signature: true

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      check_paths: true
  - pymdownx.arithmatex:
      generic: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

nav:
  - Home: index.md
  - Conventions: conventions.md
  - Derivations: derivations.md
  - Shear bias: shear_bias.md
  - Reproducing Hall & Taylor: reproduce.md
  - Posterior vs MAP: posterior.md
  - Hierarchical shear: hierarchical.md
  - Beyond the paper: beyond_paper.md
  - Realistic galaxies: realistic.md
  - Running on a survey: survey.md
  - Bring your own model: byo_model.md
  - Performance log: performance.md
  - Architecture: architecture.md
  - API reference:
      - api/index.md
      - api/render.md
      - api/profiles.md
      - api/psf.md
      - api/distributions.md
      - api/models.md
      - api/inputs.md
      - api/fit.md
      - api/bias.md
      - api/sims.md
      - api/shear.md
      - api/posterior.md
      - api/hierarchical.md
      - api/catalogue.md
      - api/reproduce.md
      - api/errors.md
