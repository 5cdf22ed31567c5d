site_name: mbplan
site_description: Sampling-based planning, MPC and model-based RL over black-box models.
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  hooks.py
  mutation/
hooks:
  - docs/hooks.py
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

extra_css:
  - stylesheets/extra.css

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.suggest
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true

plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false
            show_if_no_docstring: false
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Guides:
      - Your own dynamics: guides/own-dynamics.md
      - Your own task: guides/own-task.md
      - Many states at once: guides/many-states.md
      - MuJoCo as the model: guides/simulator.md
      - Run folders, checkpoints, eval: guides/runs.md
      - Videos and trajectories: guides/video.md
      - Sweeps: guides/sweeps.md
      - Speed and the auto choices: guides/speed.md
      - Settings: guides/settings.md
      - The lecture, drawn and live: guides/lab.md
  - Algorithms:
      - Planners (random shooting, CEM, iCEM, MPPI): algorithms/planners.md
      - PETS: algorithms/pets.md
      - PILCO: algorithms/pilco.md
      - SAC: algorithms/sac.md
      - MBPO: algorithms/mbpo.md
      - Value-guided MPC: algorithms/vmpc.md
  - Reference:
      - Command line: reference/cli.md
      - mbplan: reference/api/index.md
      - mbplan.planners: reference/api/planners.md
      - mbplan.rollout: reference/api/rollout.md
      - mbplan.mpc: reference/api/mpc.md
      - mbplan.models: reference/api/models.md
      - mbplan.tasks: reference/api/tasks.md
      - mbplan.agents: reference/api/agents.md
      - mbplan.value: reference/api/value.md
      - mbplan.plan: reference/api/plan.md
      - mbplan.sweep: reference/api/sweep.md
  - Benchmarks:
      - Overview: benchmarks/index.md
      - Planner speed: benchmarks/planners.md
      - Many states at once: benchmarks/many-states.md
      - PETS: benchmarks/pets.md
      - SAC against Stable-Baselines3: benchmarks/sac.md
      - Learning curves: benchmarks/learning.md
      - MuJoCo as the model: benchmarks/simulator.md
      - Speed and floors per CPU: benchmarks/speed.md
      - The full record: benchmarks/record.md
  - Project:
      - Contributing: contributing.md
      - How mbplan is built: architecture.md
      - Testing: testing.md
      - Dependencies: dependencies.md
      - Changelog: changelog.md
