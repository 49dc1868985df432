#!/usr/bin/env bash
# Installs what is missing, builds, and runs every test (ctest). Tests that need the real
# datasets read ../shared/data (or $ODU_DATA) and skip with a message when it is absent.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh
ctest --preset "${ODU_PRESET:-dev}" -j 2 --timeout 1200
