site_name: anysafe_trl
site_description: TorchRL components for runtime-adaptable latent safety filters (AnySafe).
repo_name: anysafe_trl
strict: true

theme:
  name: material
  font: false  # the system fonts: no request to a font CDN
  features:
    - navigation.sections
    - toc.integrate  # the page's contents in the left sidebar: the content column gets the width
    - content.code.copy

nav:
  - Home: index.md
  - README: readme.md
  - Installation: install.md
  - Concepts: concepts.md
  - Architecture: architecture.md
  - Guides:
      - World models and imagination: world_models.md
      - Safety filters: filters.md
      - Use the components in your own TorchRL script: guide_own_env.md
      - Running at scale: scale.md
  - Benchmarks:
      - Dubins car: dubins.md
      - Franka sweep: franka_sweep.md
  - API reference:
      - anysafe_trl.envs: api/envs.md
      - anysafe_trl.data: api/data.md
      - anysafe_trl.evaluation: api/evaluation.md
      - anysafe_trl.world_models: api/world_models.md
      - anysafe_trl.calibration: api/calibration.md
      - anysafe_trl.modules: api/modules.md
      - anysafe_trl.transforms: api/transforms.md
      - anysafe_trl.objectives: api/objectives.md
      - anysafe_trl.pipeline: api/pipeline.md
      - Checkpoints, recordings, threads and memory: api/utilities.md
      - anysafe_trl.tasks.dubins: api/tasks_dubins.md
      - anysafe_trl.tasks.franka_sweep: api/tasks_franka_sweep.md
      - anysafe_trl.tasks.point_mass: api/tasks_point_mass.md
  - Contributing: contributing.md
  - Changelog: changelog.md

markdown_extensions:
  - admonition
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - pymdownx.arithmatex:
      generic: true
  - toc:
      permalink: true

# MathJax is served with the site (docs/hooks/serve_mathjax.py), so math renders with no network.
extra_javascript:
  - javascripts/mathjax.js
  - assets/mathjax/tex-chtml.js

extra_css:
  - stylesheets/extra.css

hooks:
  - docs/hooks/serve_mathjax.py
  - docs/hooks/version.py
  - docs/hooks/readme.py

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]
            scoped_crossrefs: true
            relative_crossrefs: true
