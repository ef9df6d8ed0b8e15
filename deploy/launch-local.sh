#!/usr/bin/env bash
# The services started apart on one machine, as `lucidgames run` does in one process:
# a worker pool, the coordinator, and the simulated world. Ctrl-C stops them all.
# Usage: deploy/launch-local.sh [scenario] [players] [seed] [duration]
set -euo pipefail
scenario=${1:-merging}; players=${2:-3}; seed=${3:-0}; duration=${4:-8}
trap 'kill $(jobs -p) 2>/dev/null || true' EXIT
lucidgames worker --count 2 &
lucidgames coordinator --scenario "$scenario" --players "$players" --seed "$seed" &
sleep 2
lucidgames simulate --scenario "$scenario" --players "$players" --seed "$seed" --duration "$duration"
lucidgames belief
