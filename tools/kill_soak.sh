#!/usr/bin/env bash
# The long kill soak: SIGKILL at seeded moments across every stage of the smoke
# pipeline, training included, and again during the resumes, then a last resume; the
# invariants are those of tests/train.rs `kill_9_during_training_then_resume_ends_equal`
# (the CI variant, 15 kills). Usage: bash tools/kill_soak.sh [KILLS]   (default 100)
set -euo pipefail
cd "$(dirname "$0")/.."
SANERF_SOAK_KILLS="${1:-100}" cargo test --locked --test train \
    kill_9_during_training_then_resume_ends_equal -- --nocapture 2>&1 | grep -E 'kill soak|test result|panicked|trial'
