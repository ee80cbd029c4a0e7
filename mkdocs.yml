site_name: torchpref
site_description: Batch active preference-based learning of reward functions in PyTorch
docs_dir: docs
# No site_url and no repo_url: the site reads the same offline and links nowhere outside.
use_directory_urls: false

theme:
  name: material
  font: false  # no web fonts fetched from outside: the system's fonts
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy

hooks:
  - docs/hooks/cli_reference.py  # cli.md, from the argparse parser
  - docs/hooks/readme_home.py  # index.md, from README.md

exclude_docs: |
  hooks/

validation:
  nav:
    omitted_files: info  # a page outside the nav (e.g. a new results report) is still built
    not_found: warn
    absolute_links: warn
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
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.details

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks/griffe_extensions.py:MountEnvs  # envs/ is installed as torchpref.envs
              - docs/hooks/griffe_extensions.py:DoctestBlocks  # doctests shown as code
            docstring_style: google
            show_source: false
            show_root_heading: false
            show_root_toc_entry: false
            members_order: source
            heading_level: 2
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            filters: ["!^_"]

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Concepts:
      - The model, the loop and its parts: usage.md
      - Selectors: selectors.md
      - Non-batch querying: nonbatch.md
  - Tasks:
      - Tasks: tasks.md
      - MuJoCo and kinematics tasks: tasks_mujoco.md
  - Your own task and data:
      - Your own task: own_task.md
      - Your own data: own_data.md
  - Studies: studies.md
  - Learned features:
      - Learned features: features.md
      - Trajectories in pools: pool_trajectories.md
  - CLI reference: cli.md
  - API reference:
      - reference/index.md
      - torchpref.learner: reference/learner.md
      - torchpref.pool: reference/pool.md
      - torchpref.objectives: reference/objectives.md
      - torchpref.selectors: reference/selectors.md
      - torchpref.posterior: reference/posterior.md
      - torchpref.likelihood: reference/likelihood.md
      - torchpref.users: reference/users.md
      - torchpref.population: reference/population.md
      - torchpref.experiment: reference/experiment.md
      - torchpref.study: reference/study.md
      - torchpref.envs: reference/envs.md
      - torchpref.features: reference/features.md
      - torchpref.callbacks: reference/callbacks.md
      - torchpref.optim: reference/optim.md
      - torchpref.behaviour: reference/behaviour.md
      - torchpref.parallel: reference/parallel.md
      - torchpref.registry: reference/registry.md
      - torchpref.errors: reference/errors.md
      - torchpref.cli: reference/cli.md
  - Reproducing the paper: reproducing.md
  - Results:
      - Measured results: results.md
      - Same work, paired: results/same_work.md
      - "Population study: Driver": results/population/driver/report.md
      - "Population study: Tosser": results/population/tosser/report.md
  - Contributing: contributing.md
  - Architecture: architecture.md

extra:
  generator: false  # no "Made with Material" link: the site links nowhere outside
