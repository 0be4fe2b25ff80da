#!/usr/bin/env bash
# One-time set-up of a fresh Debian machine for building and testing xnav.
# Idempotent: safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi

rustup component add rustfmt clippy >/dev/null 2>&1 || true
