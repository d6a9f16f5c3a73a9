site_name: clvit
site_description: Caveline detection for AUV navigation inside underwater caves (CL-ViT, IROS 2023)
docs_dir: docs
# The pages link to ../BENCHMARKS.md and ../README.md, which live outside docs/ (tests/test_docs.py
# checks those links); mkdocs reports them as info, not as warnings.
validation:
  links:
    not_found: info
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - CLI and JSON fields: cli.md
  - Training: training.md
  - Models: models.md
  - Speed: speed.md
  - Post-processing: postprocessing.md
  - Detection and export: detection.md
  - ROS: ros.md
  - Closed loop (sim): sim.md
  - On the vehicle (follow): follow.md
  - Weak supervision: weak-supervision.md
  - Review app: review-app.md
  - Annotation formats: formats.md
  - Synthetic data: synthetic-data.md
  - The shipped checkpoint: model-card.md
  - Development: development.md
  - Mutation testing: mutation.md
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - fenced_code
