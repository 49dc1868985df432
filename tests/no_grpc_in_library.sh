#!/usr/bin/env bash
# The library module (server/library) stays free of gRPC, protobuf and spdlog: in its public
# headers, and in the programs that link it without the service (library_test, bench_startup).
# Usage: no_grpc_in_library.sh SOURCE_DIR BINARY...
set -euo pipefail
src="$1"; shift
fail=0
if grep -rnE '#include [<"](grpc|grpcpp|google/protobuf|spdlog)/|\.pb\.h"' "$src/server/library/include"; then
  echo "FAIL: a public header of odu_library includes gRPC, protobuf or spdlog"; fail=1
fi
for bin in "$@"; do
  if [ ! -x "$bin" ]; then echo "FAIL: $bin is not built"; fail=1; continue; fi
  if libs=$(ldd "$bin" | grep -E 'libgrpc|libgpr|libprotobuf|libspdlog'); then
    echo "FAIL: $bin loads $libs"; fail=1
  fi
  if syms=$(nm -C "$bin" | grep -E ' (grpc|grpc_impl|google::protobuf|spdlog)::' | head -5) &&
     [ -n "$syms" ]; then
    echo "FAIL: $bin has gRPC/protobuf/spdlog symbols:"; echo "$syms"; fail=1
  fi
  [ "$fail" = 0 ] && echo "ok: $bin links no gRPC, protobuf or spdlog"
done
exit "$fail"
