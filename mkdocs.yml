# The docs site: `.venv/bin/mkdocs build --strict` (scripts/test.sh runs it) or `mkdocs serve`.
# strict + validation: a broken link, a missing anchor or a page left out of the nav fails.
site_name: HCG
site_description: Cluttered-scene grasping at simulator speed
docs_dir: docs
site_dir: target/site
theme:
  name: mkdocs
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
  - attr_list
nav:
  - Home: index.md
  - Install: install.md
  - Envs and gymnasium: envs.md
  - The server: server.md
  - Security: security.md
  - The expert planner: expert.md
  - Expert datasets: datasets.md
  - Training: training.md
  - Evaluation protocol: evaluation.md
  - Results on the protocol: results.md
  - Diagnostics: diagnose.md
  - Cluster (Ray): cluster.md
  - The task: task.md
  - Seeding: seeding.md
  - Architecture: architecture.md
  - Testing: testing.md
  - Reports:
      - Performance: reports/performance.md
      - Expert: reports/expert.md
      - Learning results: reports/learning.md
      - Diagnostics: reports/diagnostics.md
      - Request fuzzer: reports/request-fuzzer.md
  - Experiments:
      - Experiment log: experiments/index.md
      - How cpu-small was chosen: experiments/cpu-small.md
