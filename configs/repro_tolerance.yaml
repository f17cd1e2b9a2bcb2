# `make check-repro` (scripts/check_repro.py): how far a reproduced metric may move from the
# committed one before it is reported. A metric is "key path" as `dvc metrics diff` names it,
# "<file>:<key>" (nested keys joined by "."); the first rule whose glob matches decides, else
# `default`. A number is within tolerance when |new - old| <= abs + rel * |old|; anything else
# (text, a metric that appeared or vanished) must be equal.
#
# On the same CPU model the pipeline reproduces bit for bit (README "Reproducing"), so the default
# is exact. Timings, sizes of logs and run ids change every run and are not compared.
default: {abs: 0.0, rel: 0.0}
ignore:
  - "*seconds*"
  - "*_s"
  - "*/wall_s*"
  - "*fps*"
  - "*per_second*"
  - "*_ms"
  - "*overhead_share*"
  - "*:run_id"
  - "*:parent_run_id"
  - "*:experiment_id"
  - "*:tracking_uri"
  - "*:resumed"
  - "*/mlflow_run.json:*"
  - "reports/register/*version*"      # registry version numbers count this store's registrations
  - "reports/freeze/*:version"
  - "reports/register/*:*run_id"
  - "*_at"                            # timestamps
  - "*:time"
rules:
  # Lightning's last.ckpt holds the loops' run state: its size moves by tens of bytes run to run
  - {match: "*:checkpoint_mb", rel: 0.001}
  # the closed loop's comfort metrics (Savitzky-Golay derivatives, in scipy) moved by <= 2e-14
  # relative between an AMD EPYC with AVX-512 and one without, with the CPU pins of
  # src/lapla/__init__.py (every other closed-loop value equal); scipy's bundled OpenBLAS picks its
  # kernels by CPU (SkylakeX there, Haswell/Zen without AVX-512: a Savitzky-Golay filter's bits differ
  # between them) and is not pinned yet (OPENBLAS_CORETYPE=Haswell would be the pin)
  - {match: "*jerk*", rel: 1.0e-9}
  - {match: "*lateral_acceleration*", rel: 1.0e-9}
