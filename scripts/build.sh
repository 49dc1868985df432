#!/usr/bin/env bash
# Configures and builds odufinder (preset from $ODU_PRESET, default "dev").
set -euo pipefail
cd "$(dirname "$0")/.."
preset="${ODU_PRESET:-dev}"
cmake --preset "$preset" >/dev/null
cmake --build --preset "$preset" -j "${ODU_JOBS:-2}"
ln -sf "build/$preset/compile_commands.json" compile_commands.json
