#!/usr/bin/env bash
# Set up (if needed) and run every test.
set -eu
source "$(dirname "$0")/env.sh"
cd "$ROOT"
python -m pytest -q "$@"
