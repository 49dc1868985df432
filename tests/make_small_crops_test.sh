#!/bin/bash
# make_small_crops (bench/) on images of the Debian opencv-doc package: the split per label, the
# crop sizes, determinism, and a refused command line.
#   make_small_crops_test.sh MAKE_SMALL_CROPS [OPENCV_SAMPLES_DIR]
set -euo pipefail
tool=$1
data=${2:-/usr/share/doc/opencv-doc/examples/data}
[ -f "$data/baboon.jpg" ] || { echo "opencv-doc images not found in $data"; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# Two labels, four photos each (the same image under other names), one "Iconic" to skip.
mkdir -p "$work/in"
printf 'path\tlabel\n' > "$work/in/catalog.tsv"
for label in baboon building; do
  src="$data/$label.jpg"
  for k in 1 2 3 4; do cp "$src" "$work/in/${label}_$k.jpg"; printf '%s_%s.jpg\t%s\n' "$label" "$k" "$label" >> "$work/in/catalog.tsv"; done
  cp "$src" "$work/in/${label}_Iconic.jpg"; printf '%s_Iconic.jpg\t%s\n' "$label" "$label" >> "$work/in/catalog.tsv"
done
printf 'path\tlabel\nbaboon_1.jpg\tbaboon\n' > "$work/in/extra.tsv"

"$tool" --catalog "$work/in/catalog.tsv" --queries "$work/in/extra.tsv" --out "$work/a" \
  --views-per-label 2 --queries-per-label 1 --seed 5
"$tool" --catalog "$work/in/catalog.tsv" --queries "$work/in/extra.tsv" --out "$work/b" \
  --views-per-label 2 --queries-per-label 1 --seed 5
"$tool" --catalog "$work/in/catalog.tsv" --out "$work/c" --views-per-label 2 --seed 6

fail() { echo "FAIL: $*"; exit 1; }
[ "$(tail -n +2 "$work/a/catalog.tsv" | wc -l)" = 4 ] || fail "catalog should hold 2 views x 2 labels"
[ "$(tail -n +2 "$work/a/queries.tsv" | wc -l)" = 3 ] || fail "queries should hold 1 x 2 labels + 1 extra"
grep -q Iconic "$work/a/sources.tsv" && fail "an Iconic image was used"
diff -r "$work/a" "$work/b" > /dev/null || fail "the same seed gave different files"
cmp -s "$work/a/img/00000.jpg" "$work/c/img/00000.jpg" && fail "another seed gave the same crop"
# Every crop's longer side lies in [80, 200] (JPEG SOF0 holds height and width).
for f in "$work"/a/img/*.jpg; do
  size=$(/usr/bin/python3 - "$f" <<'PY'
import struct, sys
b = open(sys.argv[1], 'rb').read()
i = 2
while i < len(b):
    marker, length = b[i + 1], struct.unpack('>H', b[i + 2:i + 4])[0]
    if marker in (0xC0, 0xC2):
        h, w = struct.unpack('>HH', b[i + 5:i + 9])
        print(max(h, w)); break
    i += 2 + length
PY
)
  [ "$size" -ge 80 ] && [ "$size" -le 200 ] || fail "$f has longer side $size"
done
# A bad command line: exit 2 and a message naming the flag.
set +e
msg=$("$tool" --catalog "$work/in/catalog.tsv" --out "$work/d" --min-side 300 --max-side 100 2>&1)
rc=$?
set -e
[ "$rc" = 2 ] || fail "--min-side above --max-side exited $rc"
echo "$msg" | grep -q -- "--min-side" || fail "message does not name --min-side: $msg"
echo "make_small_crops_test: ok"
