#!/usr/bin/env bash
# The main job: installs what is missing, builds, starts odufinder-server on an embedded SQLite
# library (demo-out/library.db), imports a small demo catalog (opencv-doc sample images) through
# the client, retrains, and recognizes real photos of some of its objects through the server
# (box_in_scene.png: the box in clutter; graf3.png: graf1 seen from the side; leuvenB.jpg:
# leuvenA under other light), writing annotated images to demo-out/. The server then keeps
# serving on localhost:50051 until Ctrl-C (ODU_DEMO_ONESHOT=1: stop after the demo).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh
bash scripts/build.sh
samples=/usr/share/doc/opencv-doc/examples/data
out=demo-out
mkdir -p "$out"
{
  printf 'path\tlabel\n'
  for f in graf1.png box.png baboon.jpg building.jpg starry_night.jpg leuvenA.jpg fruits.jpg \
           home.jpg messi5.jpg butterfly.jpg; do
    printf '%s\t%s\n' "$samples/$f" "${f%%.*}"
  done
} > "$out/catalog.tsv"
build=build/${ODU_PRESET:-dev}
cli=$build/cli/odufinder
port=${ODU_DEMO_PORT:-50051}
server=localhost:$port
"$build/server/odufinder-server" --listen "127.0.0.1:$port" --db "$out/library.db" \
  --branching 8 --levels 5 2> "$out/server.log" &
pid=$!
trap 'kill -TERM $pid 2>/dev/null; wait $pid 2>/dev/null || true' EXIT
for _ in $(seq 100); do "$cli" health --server "$server" >/dev/null 2>&1 && break; sleep 0.1; done
"$cli" health --server "$server" || { cat "$out/server.log"; exit 1; }
"$cli" import "$out/catalog.tsv" --server "$server"   # a second run adds nothing twice
"$cli" retrain --wait --server "$server"
for q in box_in_scene.png graf3.png leuvenB.jpg; do
  "$cli" recognize --server "$server" "$samples/$q" --annotate "$out/${q%%.*}-annotated.jpg"
done
"$cli" stats --server "$server"
echo "annotated images: $out/*-annotated.jpg; server log: $out/server.log"
if [ "${ODU_DEMO_ONESHOT:-0}" != 1 ]; then
  echo "odufinder-server is serving $server (library $out/library.db); Ctrl-C to stop"
  wait $pid
fi
