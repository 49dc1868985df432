#!/usr/bin/env bash
# The main job, offline until the server exists: installs what is missing, builds, builds a
# model from a small demo catalog (opencv-doc sample images) and recognizes real photos of
# some of its objects (box_in_scene.png: the box in clutter; graf3.png: graf1 seen from the
# side; leuvenB.jpg: leuvenA under other light), writing annotated images to demo-out/.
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
bin=build/${ODU_PRESET:-dev}/cli/odufinder
"$bin" build --catalog "$out/catalog.tsv" --out "$out/demo.odumodel" --k 8 --levels 5
for q in box_in_scene.png graf3.png leuvenB.jpg; do
  "$bin" recognize --model "$out/demo.odumodel" "$samples/$q" --annotate "$out/${q%%.*}-annotated.jpg"
done
echo "annotated images: $out/*-annotated.jpg"
