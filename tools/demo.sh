#!/usr/bin/env bash
# Set up a fresh machine and run the main job: the paper's four-bar study.
source "$(dirname "$0")/env.sh"
kc_benchmark "$@"
