site_name: aniso_cpd_jax
site_description: >-
  Coherent Point Drift with an anisotropic noise covariance (Min et al., IROS 2019) in JAX:
  jit-compiled, batched, differentiable.
docs_dir: docs
site_dir: site

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      toggle:
        icon: material/weather-night
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/weather-sunny
        name: Light mode

nav:
  - Home: index.md
  - Installation: installation.md
  - User guide:
      - guide/index.md
      - Registering point sets: guide/register.md
      - Choosing parameters and troubleshooting: guide/troubleshooting.md
      - Robust starts: guide/starts.md
      - Noise models: guide/noise.md
      - Rigid and affine: guide/rigid-affine.md
      - Rigid + non-rigid: guide/rigid-nonrigid.md
      - Landmarks: guide/landmarks.md
      - Per-point uncertainty: guide/per-point-uncertainty.md
      - Inverse map: guide/inverse.md
      - Command line and files: guide/cli.md
      - Gradients: guide/gradients.md
      - Batching and sharding: guide/batching.md
      - Shape models: guide/shape-models.md
      - Geodesic kernels: guide/geodesic.md
      - Large point sets: guide/large.md
  - Benchmarks and measurements: benchmarks.md
  - The mathematics: mathematics.md
  - Architecture: architecture.md
  - API reference:
      - api/index.md
      - aniso_cpd_jax.result: api/result.md
      - aniso_cpd_jax.io: api/io.md
      - aniso_cpd_jax.datasets: api/datasets.md
      - aniso_cpd_jax.shape_model: api/shape_model.md
      - aniso_cpd_jax.transforms: api/transforms.md
      - aniso_cpd_jax.geodesic: api/geodesic.md
      - aniso_cpd_jax.noise: api/noise.md
      - aniso_cpd_jax.em: api/em.md
      - aniso_cpd_jax.percov: api/percov.md
      - aniso_cpd_jax.estep_nystrom: api/estep_nystrom.md
      - aniso_cpd_jax.surface: api/surface.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.arithmatex:
      generic: true

# the formulas are pre-rendered to MathML at build time (docs/_hooks/math.py): no script and
# no network needed to read them
hooks:
  - docs/_hooks/math.py

exclude_docs: |
  _hooks/

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            # Sphinx roles in the docstrings become links (docs/_hooks/sphinx_roles.py)
            extensions:
              - docs/_hooks/sphinx_roles.py:SphinxRoles
            docstring_style: google
            # the docstrings document grouped parameters ("beta, lam, w, tol: ...") and leave
            # types to the signatures' annotations
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            members_order: source
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: false
            separate_signature: true
            heading_level: 2
            filters: ["!^_"]

# broken links and anchors between the pages fail `mkdocs build --strict`
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
