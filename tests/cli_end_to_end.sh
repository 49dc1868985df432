#!/usr/bin/env bash
# End to end through the odufinder binary: build a model from opencv-doc samples, recognize a
# real photo of one of them (JSON), evaluate, and check the exit codes and messages of bad input.
set -euo pipefail
bin="$1"
samples="$2"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
fail() { echo "FAIL: $*" >&2; exit 1; }

{
  printf 'path\tlabel\n'
  for f in graf1.png box.png baboon.jpg building.jpg starry_night.jpg leuvenA.jpg; do
    printf '%s\t%s\n' "$samples/$f" "${f%%.*}"
  done
} > "$work/catalog.tsv"
"$bin" build --catalog "$work/catalog.tsv" --out "$work/m.odumodel" --k 8 --levels 4 \
  > "$work/build.txt" || fail "build exited $?"
grep -q "6 views, 6 objects" "$work/build.txt" || fail "build summary: $(cat "$work/build.txt")"

"$bin" recognize --model "$work/m.odumodel" "$samples/box_in_scene.png" --json \
  --annotate "$work/a.jpg" > "$work/r.json" || fail "recognize exited $?"
grep -q '"label": "box"' "$work/r.json" || fail "box not recognized: $(head -c 600 "$work/r.json")"
grep -q '"unknown": false' "$work/r.json" || fail "box_in_scene called unknown"
[ -s "$work/a.jpg" ] || fail "no annotated image"
# One schema (docs/CLI.md): an array, one element per image, the server's field names; the
# evidence when asked.
"$bin" recognize --model "$work/m.odumodel" "$samples/box_in_scene.png" --json --evidence \
  > "$work/re.json" || fail "recognize --evidence exited $?"
python3 - "$work" <<'PY' || fail "recognize --json schema: $(head -c 600 "$work/re.json")"
import json, sys
w = sys.argv[1]
plain = json.load(open(w + "/r.json"))
assert isinstance(plain, list) and len(plain) == 1, type(plain)
r = plain[0]
assert set(r) == {"image", "unknown", "objects", "model_version", "keypoints", "clusters",
                  "times_ms", "round_trip_ms"}, sorted(r)
assert r["model_version"] is None and r["round_trip_ms"] is None
assert isinstance(r["clusters"], int)
best = r["objects"][0]
assert {"label", "object_id", "view_id", "score", "confidence", "accepted", "inliers",
        "matches", "clusters", "box", "outline"} == set(best), sorted(best)
ev = json.load(open(w + "/re.json"))[0]["evidence"]
assert len(ev["keypoints"]) == r["keypoints"] and len(ev["clusters"]) == r["clusters"]
m = json.load(open(w + "/re.json"))[0]["objects"][0]["matched_keypoints"]
assert len(m) == best["inliers"] and all(0 <= k < len(ev["keypoints"]) for k in m)
PY
"$bin" build --catalog "$work/catalog.tsv" --out "$work/m2.odumodel" --k 8 --levels 4 --calibration 0 --json \
  > "$work/build.json" || fail "build --json exited $?"
python3 -c "import json,sys; b=json.load(open(sys.argv[1])); assert b['views'] == 6 and b['objects'] == 6, b" \
  "$work/build.json" || fail "build --json: $(cat "$work/build.json")"

{
  printf 'path\tlabel\n'
  printf '%s\tbox\n' "$samples/box_in_scene.png"
  printf '%s\tgraf1\n' "$samples/graf3.png"
  printf '%s\t__unknown__\n' "$samples/squirrel_cls.jpg"
} > "$work/queries.tsv"
"$bin" eval --model "$work/m.odumodel" --queries "$work/queries.tsv" --report "$work/e.json" \
  > "$work/eval.txt" || fail "eval exited $?"
for key in queries recall_at_1 recall_at_5 false_accept_rate false_reject_rate median_ms p95_ms; do
  grep -q "\"$key\"" "$work/e.json" || fail "eval JSON lacks $key"
done
grep -q '"queries": 3' "$work/e.json" || fail "eval query count"

# Bad input: exit code = status code, message names the problem.
set +e
"$bin" recognize --model "$work/missing.odumodel" "$samples/box.png" 2> "$work/err.txt"
code=$?
set -e
[ "$code" -eq 5 ] || fail "missing model: exit $code, expected 5 (NOT_FOUND)"
grep -q "missing.odumodel" "$work/err.txt" || fail "missing model message: $(cat "$work/err.txt")"

printf 'not a model' > "$work/bad.odumodel"
set +e
"$bin" recognize --model "$work/bad.odumodel" "$samples/box.png" 2> "$work/err.txt"
code=$?
set -e
[ "$code" -eq 15 ] || fail "garbage model: exit $code, expected 15 (DATA_LOSS)"

printf 'file\tname\n' > "$work/badmanifest.tsv"
set +e
"$bin" build --catalog "$work/badmanifest.tsv" --out "$work/x.odumodel" 2> "$work/err.txt"
code=$?
set -e
[ "$code" -eq 3 ] || fail "bad manifest header: exit $code, expected 3"
grep -q "badmanifest.tsv:1" "$work/err.txt" || fail "manifest message: $(cat "$work/err.txt")"

set +e
"$bin" build --catalog "$work/catalog.tsv" --out "$work/x.odumodel" --k 1 2> "$work/err.txt"
code=$?
set -e
[ "$code" -eq 3 ] || fail "--k 1: exit $code, expected 3"
grep -q "1" "$work/err.txt" || fail "--k message: $(cat "$work/err.txt")"
echo "cli end-to-end: all checks passed"
