site_name: ricol-trl
site_description: RICOL (Retrospective In-Context Online Learning) for LLM agents, on Hugging Face TRL
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

# Every link and anchor is checked (a warning; `mkdocs build --strict` fails on it).
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - mkdocs_ext/rst_docstrings.py
            docstring_options:
              # many arguments (a model, a tokenizer, a callback) are deliberately unannotated
              warn_missing_types: false
            docstring_style: google
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_source: false
            show_signature_annotations: true
            separate_signature: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            summary: true

nav:
  - Home: index.md
  - Quick start: quickstart.md
  - Concepts: concepts.md
  - The method: method.md
  - Environments:
      - Overview: environments.md
      - BabyAI-Text: envs_babyai.md
      - BabaIsAI: envs_babaisai.md
      - BabaIsAI expert: babaisai_expert.md
      - Key-door: envs_keydoor.md
  - Prompts and scoring: scoring.md
  - Rollouts: rollouts.md
  - Reflectors: reflectors.md
  - RICL and advantages:
      - RICL over a dataset: ricl.md
      - Advantages: advantages.md
      - Evidence: ricl_evidence.md
      - In-context signal: icl_signal.md
  - Trainer: trainer.md
  - Experiment tracking: tracking.md
  - Trajectory viewer: viewer.md
  - Models: models.md
  - Reliability: reliability.md
  - Extending: extending.md
  - Scaling: scaling.md
  - Troubleshooting: troubleshooting.md
  - API reference:
      - api/index.md
      - ricol_trl.trainer: api/trainer.md
      - ricol_trl.envs: api/envs.md
      - ricol_trl.experts: api/experts.md
      - ricol_trl.rollout: api/rollout.md
      - ricol_trl.trajectories: api/trajectories.md
      - ricol_trl.prompts: api/prompts.md
      - ricol_trl.scoring: api/scoring.md
      - ricol_trl.reflectors: api/reflectors.md
      - ricol_trl.ricl: api/ricl.md
      - ricol_trl.advantages: api/advantages.md
      - ricol_trl.targets: api/targets.md
      - ricol_trl.losses: api/losses.md
      - ricol_trl.grpo: api/grpo.md
      - ricol_trl.models: api/models.md
      - ricol_trl.synced: api/synced.md
      - ricol_trl.durability: api/durability.md
      - ricol_trl.cli: api/cli.md
