#!/bin/bash
# The Ascend image's entry point: load the CANN toolkit's environment, then run the command.
set -e
for env in /usr/local/Ascend/ascend-toolkit/set_env.sh /usr/local/Ascend/cann/set_env.sh; do
  if [ -f "$env" ]; then
    # shellcheck disable=SC1090
    source "$env"
    break
  fi
done
exec "$@"
