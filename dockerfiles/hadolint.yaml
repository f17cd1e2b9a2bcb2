# hadolint settings for dockerfiles/*.Dockerfile (tests/test_dockerfiles.py lints with this file).
failure-threshold: style       # any finding fails the lint
ignored:
  # Debian/Ubuntu package pins: the images install only runtime libraries (libgl1, libglib2.0-0,
  # libaio, git) from the base image's own release, whose exact patch versions change with every
  # base image rebuild; the Python stack, which decides results, is pinned by requirements.lock.
  - DL3008
