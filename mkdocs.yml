site_name: anysafe_trl
site_description: TorchRL components for runtime-adaptable latent safety filters (AnySafe).
repo_name: anysafe_trl
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

nav:
  - Home: index.md
  - Installation: install.md
  - Concepts: concepts.md
  - Architecture: architecture.md
  - Guides:
      - World models and imagination: world_models.md
      - Safety filters: filters.md
      - Use the components in your own TorchRL script: guide_own_env.md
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
      - Checkpoints and recordings: api/utilities.md
      - anysafe_trl.tasks.dubins: api/tasks_dubins.md
      - anysafe_trl.tasks.franka_sweep: api/tasks_franka_sweep.md

markdown_extensions:
  - admonition
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
  - toc:
      permalink: true

extra_javascript:
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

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
