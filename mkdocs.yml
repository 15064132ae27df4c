site_name: jaxquad
site_description: Batched, differentiable multirotor dynamics in JAX
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

# docs/execute_notebooks.py is a tool, not a page.
exclude_docs: |
  *.py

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
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences

plugins:
  - search
  - mkdocs-jupyter:
      include: ["notebooks/*.ipynb"]
      execute: false      # the test suite executes the notebooks; the site shows their stored outputs
      include_source: true
      cache: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]      # read the checkout's source, statically
          options:
            docstring_style: google
            docstring_options:
              returns_multiple_items: false   # a Returns: paragraph is one description
            filters: public
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_if_no_docstring: true   # every name of __all__, documented or not
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            heading_level: 2

nav:
  - Getting started: index.md
  - User guide:
      - Python API: python-api.md
      - Conventions and the force model: conventions.md
      - Command line: command-line.md
      - Parameter files: parameter-files.md
      - Trajectories and control: trajectories-and-control.md
      - Wind and the ground: wind.md
      - System identification: identification.md
      - PX4 flight logs: px4-logs.md
      - Monte-Carlo studies: sweeps.md
      - Controller tuning: tuning.md
      - Car, sizing, motors: models.md
      - Performance: performance.md
      - Development and the fast layer: development.md
  - Notebooks:
      - Quickstart: notebooks/01_quickstart.ipynb
      - Monte Carlo: notebooks/02_monte_carlo.ipynb
      - Trajectory tracking: notebooks/03_trajectory_tracking.ipynb
      - System identification: notebooks/04_system_identification.ipynb
      - Car, sizing and motors: notebooks/05_car_sizing_motors.ipynb
      - Wind: notebooks/06_wind.ipynb
      - PX4 logs: notebooks/07_px4_logs.ipynb
      - Controller tuning: notebooks/08_tuning.ipynb
  - API reference:
      - Overview: api/index.md
      - jaxquad: api/jaxquad.md
      - jaxquad.control: api/control.md
      - jaxquad.trajectory: api/trajectory.md
      - jaxquad.flatness: api/flatness.md
      - jaxquad.sysid: api/sysid.md
      - jaxquad.sweep: api/sweep.md
      - jaxquad.tuning: api/tuning.md
      - jaxquad.wind: api/wind.md
      - jaxquad.sensors: api/sensors.md
      - jaxquad.ground: api/ground.md
      - jaxquad.motor: api/motor.md
      - jaxquad.sizing: api/sizing.md
      - jaxquad.io: api/io.md
      - jaxquad.plots: api/plots.md
