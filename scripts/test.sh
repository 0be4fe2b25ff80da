#!/usr/bin/env bash
# The test command (README): everything CI checks, on a bare machine, no hardware.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace
