#!/usr/bin/env bash
# Set up (if needed) and run every test.
source "$(dirname "$0")/env.sh"
python -m pytest -q "$@"
