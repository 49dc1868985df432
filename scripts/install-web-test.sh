#!/usr/bin/env bash
# What the web page's test (tests/web/page_test.mjs, ctest web_page) needs beyond the build:
# Debian's Chromium (and Node.js when the machine has none) and playwright-core
# from the npm registry, at the version tests/web/package-lock.json pins, into tests/web/
# node_modules. Node.js: the machine's own when it has one (playwright-core needs 20 or later),
# else Debian's. Never downloads a browser: the test drives /usr/bin/chromium.
set -euo pipefail
cd "$(dirname "$0")/../tests/web"
missing=()
dpkg-query -W -f='${Status}' chromium 2>/dev/null | grep -q "install ok installed" || missing+=(chromium)
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then missing+=(nodejs npm); fi
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"
fi
want=$(sed -n 's/.*"playwright-core": "\(.*\)".*/\1/p' package.json | head -1)
have=$(sed -n 's/.*"version": "\(.*\)".*/\1/p' node_modules/playwright-core/package.json 2>/dev/null | head -1 || true)
if [ "$have" != "$want" ]; then
  echo "installing: playwright-core $want (npm ci in tests/web)"
  PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm ci --no-audit --no-fund --loglevel=error
fi
