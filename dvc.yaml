# The LaPla pipeline. Each stage: one entry point in pipeline/, logic in src/lapla/,
# params from its own params.yaml section, metrics and plots declared here.
stages:
  extract:
    cmd: python pipeline/extract.py
    deps:
      - pipeline/extract.py
      - src/lapla/data
      - src/lapla/io.py
      - src/lapla/config/__init__.py
      - src/lapla/config/extract.py
    params:
      - base.seed
      - extract
    outs:
      - data/extract
    metrics:
      - reports/extract/metrics.json:
          cache: false
      - reports/extract/mlflow_run.json:
          cache: false
    plots:
      - reports/extract/samples.png:
          cache: false
