#!/usr/bin/env bash
# Installs the Debian 12 packages odufinder builds, tests and runs with.
# The Dockerfile installs the same list (keep the two in step).
set -euo pipefail
PACKAGES=(
  build-essential cmake pkg-config git ca-certificates
  libopencv-dev opencv-doc
  libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler
  libabsl-dev libeigen3-dev libsqlite3-dev sqlite3 libspdlog-dev
  libgtest-dev libgmock-dev libbenchmark-dev
  libcli11-dev nlohmann-json3-dev libpcl-dev libssl-dev openssl python3 python3-yaml
  python3-grpcio python3-protobuf python3-numpy python3-opencv
  libturbojpeg0-dev prometheus-cpp-dev
  libpq-dev postgresql-15 postgresql-client-15
  clang-14 clang-format clang-tidy-14
  libcpp-httplib-dev
)
missing=()
for p in "${PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"
fi
