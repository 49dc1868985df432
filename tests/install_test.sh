#!/usr/bin/env bash
# What a robot team installs, used as they would (issue 15):
#   1. `cmake --install` of the components client_dev and python into a fresh prefix; the files
#      are where they should be;
#   2. a program of their own (tests/install_consumer) configured with find_package(odufinder
#      CONFIG) against that prefix, built, and run against a real odufinder-server;
#   3. the same program built with g++ and `pkg-config --cflags --libs odufinder-client
#      odufinder-client-roi`, and run;
#   4. the Python package imported from the prefix (not the build tree), asking the server;
#   5. `cpack -G DEB`: three packages, their contents and dependencies read with dpkg-deb.
# Usage: install_test.sh BUILD_DIR SOURCE_DIR ODUFINDER_SERVER
set -euo pipefail
build="$1"; src="$2"; srv="$3"
work=$(mktemp -d)
pid=""
cleanup() { [ -n "$pid" ] && kill -9 "$pid" 2>/dev/null; rm -rf "$work"; }
trap cleanup EXIT
fail() { echo "FAIL: $*" >&2; exit 1; }
prefix="$work/prefix"

# 1. install
for c in client_dev python; do
  cmake --install "$build" --prefix "$prefix" --component "$c" > "$work/install-$c.log" ||
    fail "cmake --install --component $c: $(cat "$work/install-$c.log")"
done
libdir=$(cd "$prefix" && ls -d lib*/libodufinder-client.so 2>/dev/null | head -1 | xargs -r dirname)
[ -n "$libdir" ] || fail "no libodufinder-client.so under $prefix: $(cd "$prefix" && find . -type f)"
for f in include/odu/client/client.h include/odu/client/learn.h include/odu/client/roi.h \
         "$libdir/libodufinder-client.so" "$libdir/libodufinder-client-roi.so" \
         "$libdir/cmake/odufinder/odufinderConfig.cmake" \
         "$libdir/cmake/odufinder/odufinderConfigVersion.cmake" \
         "$libdir/cmake/odufinder/odufinderTargets.cmake" \
         "$libdir/pkgconfig/odufinder-client.pc" "$libdir/pkgconfig/odufinder-client-roi.pc" \
         lib/python3/dist-packages/odufinder/__init__.py \
         lib/python3/dist-packages/odufinder/v1/odufinder_pb2.py \
         lib/python3/dist-packages/odufinder/v1/odufinder_pb2_grpc.py \
         share/odufinder/examples/recognize_rois.py; do
  [ -e "$prefix/$f" ] || fail "not installed: $f"
done
# Nothing of the source or build tree leaks into the installed package files.
if grep -rl -e "$src" -e "$build" "$prefix/$libdir/cmake" "$prefix/$libdir/pkgconfig"; then
  fail "installed package files name the source or build tree"
fi
# The libraries carry the protobuf code; the headers need no generated header.
grep -q "odufinder" <(nm -D --defined-only "$prefix/$libdir/libodufinder-client.so") ||
  fail "libodufinder-client.so defines no odufinder symbols"
if grep -l -E '^#include .*(pb\.h|odu/core)' "$prefix"/include/odu/client/*.h; then
  fail "an installed header includes generated or internal headers"
fi

# A server to talk to.
"$srv" --listen 127.0.0.1:0 --db "$work/lib.db" --port-file "$work/port" 2> "$work/server.log" &
pid=$!
for _ in $(seq 300); do [ -s "$work/port" ] && break; sleep 0.1; done
[ -s "$work/port" ] || fail "server did not start: $(tail -5 "$work/server.log")"
S="127.0.0.1:$(cat "$work/port")"

# 2. find_package
cmake -S "$src/tests/install_consumer" -B "$work/consumer" -DCMAKE_PREFIX_PATH="$prefix" \
  -DCMAKE_BUILD_TYPE=Release > "$work/consumer.log" 2>&1 || fail "configure: $(cat "$work/consumer.log")"
cmake --build "$work/consumer" -j 2 >> "$work/consumer.log" 2>&1 || fail "build: $(cat "$work/consumer.log")"
out=$("$work/consumer/consumer" "$S") || fail "consumer (find_package) exited $?"
[ "$out" = "SERVING objects=0 views=0" ] || fail "consumer printed: $out"
ldd "$work/consumer/consumer" | grep "$prefix/$libdir/libodufinder-client.so" >/dev/null ||
  fail "consumer does not load the installed library: $(ldd "$work/consumer/consumer")"

# 3. pkg-config
export PKG_CONFIG_PATH="$prefix/$libdir/pkgconfig"
flags=$(pkg-config --cflags --libs odufinder-client odufinder-client-roi) || fail "pkg-config"
pyversion=$(sed -n 's/__version__ = "\(.*\)"/\1/p' "$prefix/lib/python3/dist-packages/odufinder/_version.py")
[ "$(pkg-config --modversion odufinder-client)" = "$pyversion" ] || fail "versions differ"
# shellcheck disable=SC2086
g++ -std=c++17 -O1 "$src/tests/install_consumer/main.cc" -o "$work/consumer-pc" $flags \
  -Wl,-rpath,"$prefix/$libdir" 2> "$work/pc.log" || fail "g++ with pkg-config: $(cat "$work/pc.log")"
out=$("$work/consumer-pc" "$S") || fail "consumer (pkg-config) exited $?"
[ "$out" = "SERVING objects=0 views=0" ] || fail "consumer-pc printed: $out"

# 4. python from the prefix
PYTHONPATH="$prefix/lib/python3/dist-packages" PYTHONDONTWRITEBYTECODE=1 /usr/bin/python3 - "$S" "$prefix" <<'PY' || fail "python from the prefix"
import sys, odufinder
assert odufinder.__file__.startswith(sys.argv[2]), odufinder.__file__
with odufinder.Client(sys.argv[1]) as c:
    assert c.health()
    assert c.stats().objects == 0
print("python", odufinder.__version__, "from", odufinder.__file__)
PY
kill -TERM "$pid"; wait "$pid" || fail "server exited $? on SIGTERM"; pid=""

# 5. Debian packages
(cd "$work" && cpack -G DEB --config "$build/CPackConfig.cmake" -B "$work/debs" > "$work/cpack.log" 2>&1) ||
  fail "cpack: $(tail -30 "$work/cpack.log")"
deb() { ls "$work"/debs/"$1"_*.deb 2>/dev/null | head -1; }
for p in odufinder-server odufinder-client-dev python3-odufinder; do
  [ -n "$(deb $p)" ] || fail "no $p package: $(ls "$work/debs")"
done
for p in odufinder-server odufinder-client-dev python3-odufinder; do
  dpkg-deb -c "$(deb $p)" | awk '{print $NF}' > "$work/$p.files"
done
has() { grep -qx -- "$2" "$work/$1.files" || fail "$1 lacks $2"; }
has odufinder-server ./usr/bin/odufinder-server
has odufinder-server ./usr/bin/odufinder
has odufinder-client-dev ./usr/include/odu/client/client.h
has odufinder-client-dev ./usr/lib/cmake/odufinder/odufinderConfig.cmake
has odufinder-client-dev ./usr/lib/pkgconfig/odufinder-client.pc
grep -q "usr/lib/libodufinder-client.so.0" "$work/odufinder-client-dev.files" ||
  fail "odufinder-client-dev lacks the shared library"
has python3-odufinder ./usr/lib/python3/dist-packages/odufinder/__init__.py
has python3-odufinder ./usr/lib/python3/dist-packages/odufinder/v1/odufinder_pb2_grpc.py
dpkg-deb -f "$(deb python3-odufinder)" Depends | grep python3-grpcio >/dev/null || fail "python deps"
dpkg-deb -f "$(deb python3-odufinder)" Architecture | grep -x all >/dev/null || fail "python arch"
dpkg-deb -f "$(deb odufinder-server)" Depends | grep libgrpc >/dev/null || fail "server deps (shlibdeps)"
# No test or benchmark binary, no build-tree file in any package.
for p in odufinder-server odufinder-client-dev python3-odufinder; do
  if grep -E "_test|bench_|\.o$|CMakeFiles" "$work/$p.files"; then fail "$p holds build files"; fi
done
echo "install test: prefix, find_package, pkg-config, python and 3 Debian packages OK"
