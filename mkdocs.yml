site_name: rcmqp
site_description: Torque-level, constraint-consistent control of surgical robots through a trocar
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  generated/
  figures.py
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: null
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
nav:
  - Home: index.md
  - Concepts: concepts.md
  - Writing a task: custom-task.md
  - Backends and their status: backends.md
  - Scenarios and experiments: experiments.md
  - Gain tuning: tuning.md
  - Simulation and sensing: simulation.md
  - Viewer and video: watching.md
  - Several arms and other robots: platform.md
  - From simulation to the FR3: robot.md
  - Rehearse on a simulated FR3: rehearse.md
  - The math: math.md
  - Observer and state estimate: observer.md
  - Admittance, guiding by hand: admittance.md
  - Energy and the energy tank: energy.md
  - Benchmarks: benchmarks.md
  - API reference:
      - Tasks and stack: reference/tasks.md
      - Limits: reference/limits.md
      - Backends: reference/solvers.md
      - Runtime: reference/runtime.md
      - Simulation: reference/sim.md
      - Applications: reference/app.md
