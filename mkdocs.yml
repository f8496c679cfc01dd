# The documentation site: `pip install -c constraints.txt -e ".[docs]"`, then `mkdocs serve`
# (live preview) or `mkdocs build --strict` (what CI runs; the site goes to site/).
site_name: cac — Contraction Actor-Critic
site_description: Contraction-guided reinforcement learning for robust path tracking
docs_dir: docs
site_dir: site

theme:
  name: material
  # No web fonts: the site reads the same offline (a robot lab, a cluster without internet).
  font: false
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# Every link, anchor and page is checked: a warning fails `mkdocs build --strict`.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Tutorials:
      - Quick start: quickstart.md
      - Your own robot: own-robot.md
      - Your own controller: own-controller.md
      - Sweeps, locally and on Ray: sweeps.md
      - Robustness and sim-to-real: robustness.md
      - Deploying on a TurtleBot3: turtlebot.md
  - Architecture: architecture.md
  - API reference:
      - cac.systems: api/systems.md
      - cac.sim: api/sim.md
      - cac.eval: api/eval.md
      - cac.models: api/models.md
      - cac.certificates: api/certificates.md
      - cac.rl: api/rl.md
      - cac.control: api/control.md
      - cac.algos: api/algos.md
      - cac.runs: api/runs.md
      - cac.experiments: api/experiments.md
      - cac.deploy: api/deploy.md
      - cac.integrations: api/integrations.md
      - cac.ros2: api/ros2.md
      - Foundation: api/foundation.md
      - cac.cli: api/cli.md

# The Python files are the build's extension and the tutorials' examples (shown by snippets).
exclude_docs: |
  *.py

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      # architecture.md includes ARCHITECTURE.md from the project root; a missing file fails.
      base_path: !relative $config_dir
      check_paths: true

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            # The docstrings' Sphinx roles become cross-references, their short names resolved
            # in the scope of the documented object (docs/sphinx_roles.py).
            extensions:
              - docs/sphinx_roles.py:SphinxRoles
            show_submodules: true
            show_if_no_docstring: true
            # Private names and dunders stay out, except the call of a Controller.
            filters: ["!^_", "^__call__$"]
            show_root_heading: false
            show_source: false
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            heading_level: 2
