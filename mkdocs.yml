# The documentation site: `make docs` (docs/gen_reference.py writes the reference pages from the
# code, then `mkdocs build --strict`: a broken link or a page left out of the navigation fails).
# MkDocs with Material: the pages are the Markdown the project already writes (no reST to learn),
# its search works offline, and strict mode checks every link and anchor.
site_name: LMEE
site_description: Soft-fingered manipulation, reproduced end to end
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features: [navigation.sections, navigation.top, content.code.copy, search.highlight]
markdown_extensions:
  - tables
  - admonition
  - toc: {permalink: true}
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  gen_reference.py
nav:
  - Home: index.md
  - Tutorials:
      - Reproduce the paper: tutorials/reproduce.md
      - A first lab campaign on sim-lab: tutorials/first-lab-campaign.md
  - How-to guides:
      - Connect a real hand: how-to/real-hand.md
      - The queue, schedules and notifications: how-to/lab-queue.md
      - The lab service (lmee serve): how-to/lab-service.md
      - Campaigns, reanalysis and SLURM: how-to/workflow.md
      - The run catalogue and PostgreSQL: how-to/catalogue.md
      - Adaptive campaigns: how-to/adaptive.md
      - "Run files: extract, recover, archive": how-to/run-files.md
      - The live view and review files: how-to/live-view.md
      - Reanalyse in Python: how-to/reanalyse.md
  - Explanation:
      - Architecture: explanation/architecture.md
      - The model and its two solvers: explanation/model.md
      - Identification and its flags: explanation/identification.md
      - The paper's claims: explanation/claims.md
      - The lab under faults: explanation/reliability.md
  - Reference:
      - The command line: reference/cli.md
      - The campaign config: reference/config.md
      - The run-file format: runfile.md
      - The Python API: reference/api.md
  - Performance: performance.md
  - Changes: changelog.md
  - Developing LMEE: development.md
