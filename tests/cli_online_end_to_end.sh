#!/usr/bin/env bash
# The online odufinder commands end to end against a real odufinder-server on a free port:
# import (twice: the second adds nothing), retrain --wait, recognize --json (one image, and
# three in flight), eval, objects, views, stats, backup, delete-view, delete-object, health; the
# exit codes and messages on bad input and on a stopped server. With ../shared/data (or
# $ODU_DATA): the same on a smvs-dvd subset (first 15 DVDs and their queries). Then trust
# (issue 12): `token new`, a TLS server with a tokens file, --token-file and $ODUFINDER_TOKEN,
# --tls-ca, and the refusals (plaintext beyond loopback, a token in plaintext, no token).
# Usage: cli_online_end_to_end.sh ODUFINDER ODUFINDER_SERVER OPENCV_SAMPLES [DATA_DIR]
set -euo pipefail
cli="$1"; srv="$2"; samples="$3"; data="${ODU_DATA:-${4:-}}"
work=$(mktemp -d)
pid=""
cleanup() { [ -n "$pid" ] && kill -9 "$pid" 2>/dev/null; rm -rf "$work"; }
trap cleanup EXIT
fail() { echo "FAIL: $*" >&2; [ -f "$work/server.log" ] && tail -20 "$work/server.log" >&2; exit 1; }

start_server() {
  rm -f "$work/port"
  mkdir -p "$work/backups"
  local db=$1; shift
  "$srv" --listen 127.0.0.1:0 --db "$work/$db" --port-file "$work/port" --branching 8 --levels 4 \
    --max-keypoints 600 --upsample-first-octave false --calibration-queries 40 \
    --backup-dir "$work/backups" "$@" 2>> "$work/server.log" &
  pid=$!
  for _ in $(seq 300); do [ -s "$work/port" ] && break; sleep 0.1; done
  [ -s "$work/port" ] || fail "server did not start"
  S="127.0.0.1:$(cat "$work/port")"
}
stop_server() { kill -TERM "$pid"; wait "$pid" || fail "server exited $? on SIGTERM"; pid=""; }

start_server lib.db
"$cli" health --server "$S" | grep -q SERVING || fail "health"
# Before the first retrain: recognize says what to do, exit 9 (FAILED_PRECONDITION).
set +e
"$cli" recognize --server "$S" "$samples/box_in_scene.png" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 9 ] || fail "recognize before retrain exited $rc"
grep -q "Retrain" "$work/err" || fail "no hint to retrain: $(cat "$work/err")"

{
  printf 'path\tlabel\n'
  for f in graf1.png box.png baboon.jpg building.jpg starry_night.jpg leuvenA.jpg; do
    printf '%s\t%s\n' "$samples/$f" "${f%%.*}"
  done
} > "$work/catalog.tsv"
"$cli" import "$work/catalog.tsv" --server "$S" --json > "$work/imp1.json"
grep -q '"added": 6' "$work/imp1.json" || fail "first import: $(cat "$work/imp1.json")"
"$cli" import "$work/catalog.tsv" --server "$S" --json > "$work/imp2.json"
grep -q '"added": 0' "$work/imp2.json" && grep -q '"duplicates": 6' "$work/imp2.json" ||
  fail "second import added again: $(cat "$work/imp2.json")"
"$cli" retrain --wait --server "$S" > "$work/retrain.txt" 2> "$work/retrain.err" || fail "retrain exited $?"
# Not a terminal: the progress is lines on stderr (each phase's start and end at least).
grep -qE '^tree [0-9]+/[0-9]+$' "$work/retrain.err" && grep -qx 'done 1/1' "$work/retrain.err" ||
  fail "no progress lines on a non-terminal: $(cat "$work/retrain.err")"
grep -q "model 1: 6 views, 6 objects" "$work/retrain.txt" || fail "retrain: $(cat "$work/retrain.txt")"

"$cli" recognize --server "$S" "$samples/box_in_scene.png" --json --annotate "$work/a.jpg" \
  > "$work/r.json" || fail "recognize exited $?"
grep -q '"label": "box"' "$work/r.json" || fail "box not recognized: $(head -c 500 "$work/r.json")"
grep -q '"unknown": false' "$work/r.json" || fail "box_in_scene called unknown"
grep -q '"model_version": 1' "$work/r.json" || fail "no model version"
[ -s "$work/a.jpg" ] || fail "no annotated image"
# Several images, 3 in flight: one answer each, in the order given (each answer's keypoint count
# is the one a call with that image alone gets).
"$cli" recognize --server "$S" "$samples/box_in_scene.png" "$samples/box.png" \
  "$samples/graf3.png" --json --in-flight 3 > "$work/r3.json" || fail "recognize x3 exited $?"
for n in box_in_scene.png box.png graf3.png; do
  "$cli" recognize --server "$S" "$samples/$n" --json > "$work/one-$n.json" || fail "recognize $n"
done
python3 - "$work" <<'PY' || fail "recognize x3: $(head -c 800 "$work/r3.json")"
import json, sys
w = sys.argv[1]
answers = json.load(open(w + "/r3.json"))
names = ("box_in_scene.png", "box.png", "graf3.png")
alone = [json.load(open(w + "/one-" + n + ".json"))[0]["keypoints"] for n in names]
assert [a["keypoints"] for a in answers] == alone, ([a["keypoints"] for a in answers], alone)
assert len(set(alone)) == 3, alone
assert [a["image"].rsplit("/", 1)[1] for a in answers] == list(names)
PY
set +e
"$cli" recognize --server "$S" "$samples/box.png" --in-flight 0 2> "$work/err"; rc=$?
set -e
[ "$rc" != 0 ] && grep -q "in-flight" "$work/err" || fail "--in-flight 0 accepted ($rc)"

{
  printf 'path\tlabel\n'
  printf '%s\tbox\n' "$samples/box_in_scene.png"
  printf '%s\tgraf1\n' "$samples/graf3.png"
  printf '%s\tleuvenA\n' "$samples/leuvenB.jpg"
} > "$work/queries.tsv"
"$cli" eval --server "$S" --queries "$work/queries.tsv" --report "$work/eval.json" > "$work/eval.txt" \
  || fail "eval exited $?"
grep -q '"recall_at_1": 1' "$work/eval.json" || fail "online eval: $(cat "$work/eval.txt")"
"$cli" eval --server "$S" --queries "$work/queries.tsv" --json > "$work/eval-stdout.json" \
  || fail "eval --json exited $?"
python3 -c "import json,sys; r=json.load(open(sys.argv[1])); assert r['recall_at_1'] == 1, r" \
  "$work/eval-stdout.json" || fail "eval --json on stdout: $(head -c 300 "$work/eval-stdout.json")"
# One schema online and offline (docs/CLI.md): the same fields, a model file's answer differing
# only in having no model version and no round trip; the evidence when asked.
"$cli" build --catalog "$work/catalog.tsv" --out "$work/m.odumodel" --k 8 --levels 4 \
  --max-keypoints 600 --upsample-first-octave false --calibration 0 > /dev/null || fail "offline build"
"$cli" recognize --model "$work/m.odumodel" "$samples/box_in_scene.png" --json --evidence \
  > "$work/off.json" || fail "offline recognize"
"$cli" recognize --server "$S" "$samples/box_in_scene.png" --json --evidence \
  > "$work/on.json" || fail "online recognize --evidence"
python3 - "$work" <<'PY' || fail "online and offline JSON differ: $(head -c 400 "$work/on.json")"
import json, sys
w = sys.argv[1]
off, on = json.load(open(w + "/off.json")), json.load(open(w + "/on.json"))
assert isinstance(off, list) and isinstance(on, list) and len(off) == len(on) == 1
off, on = off[0], on[0]
assert set(off) == set(on), (sorted(off), sorted(on))
assert set(off["objects"][0]) == set(on["objects"][0]), (off["objects"][0], on["objects"][0])
assert set(off["evidence"]) == set(on["evidence"]) == {"keypoints", "clusters", "radius"}
assert set(off["times_ms"]) == set(on["times_ms"])
assert on["model_version"] == 1 and off["model_version"] is None
assert on["objects"][0]["label"] == off["objects"][0]["label"] == "box"
best = on["objects"][0]
assert len(best["matched_keypoints"]) == best["inliers"]
assert len(on["evidence"]["keypoints"]) == on["keypoints"]
PY

# One CLI (issue 15). add-view of an imported file adds nothing (the same request id as
# import's), and a view's source is the file it came from.
"$cli" add-view box "$samples/box.png" --server "$S" --json > "$work/again.json" || fail "add-view again"
grep -q '"duplicate": true' "$work/again.json" || fail "add-view of an imported file added: $(cat "$work/again.json")"
"$cli" views box --server "$S" --json > "$work/views2.json" || fail "views box"
grep -q "\"source\": \"$samples/box.png\"" "$work/views2.json" || fail "views source: $(cat "$work/views2.json")"
# The recognizer flags a server takes reach it per call; the others are refused, not dropped.
"$cli" recognize --server "$S" "$samples/box_in_scene.png" --min-confidence 1 --json > "$work/strict.json"
grep -q '"unknown": true' "$work/strict.json" || fail "--min-confidence 1 did not reach the server"
"$cli" recognize --server "$S" "$samples/box_in_scene.png" --no-verify --json > "$work/nover.json"
if grep -q '"inliers": [1-9]' "$work/nover.json"; then fail "--no-verify did not reach the server"; fi
calls_before=$("$cli" stats --server "$S" --json | grep -o '"recognize_calls": [0-9]*')
for bad in "--ratio 0.7" "--refine-top 3" "--radius-formula paper"; do
  set +e
  # shellcheck disable=SC2086
  "$cli" recognize --server "$S" "$samples/box_in_scene.png" $bad 2> "$work/err"; rc=$?
  set -e
  [ "$rc" = 3 ] && grep -q -- "${bad%% *} applies to a model file" "$work/err" ||
    fail "online $bad exited $rc: $(cat "$work/err")"
done
# --annotate is checked before the call; usage errors exit 3; --version.
set +e
"$cli" recognize --server "$S" "$samples/box_in_scene.png" --annotate "$work/a.bmpx" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 3 ] && grep -q "a.bmpx: no image format" "$work/err" || fail "--annotate .bmpx exited $rc"
[ "$("$cli" stats --server "$S" --json | grep -o '"recognize_calls": [0-9]*')" = "$calls_before" ] ||
  fail "refused recognize commands still called the server"
set +e
"$cli" recognize --server "$S" --no-such-flag "$samples/box.png" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 3 ] || fail "an unknown flag exited $rc (want 3)"
# The shared flags before the command as well as after it; refused where nothing uses them.
"$cli" --server "$S" --json objects > "$work/objects-before.json" || fail "--server before objects"
grep -q '"label": "box"' "$work/objects-before.json" || fail "objects: $(cat "$work/objects-before.json")"
set +e
"$cli" --server "$S" build --catalog "$work/catalog.tsv" --out "$work/m.odu" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 3 ] && grep -q -- "--server is for the commands that talk to a server" "$work/err" ||
  fail "--server before build exited $rc: $(cat "$work/err")"
"$cli" --version | grep -qE '^odufinder [0-9]+\.[0-9]+\.[0-9]+$' || fail "--version"
[ "$("$srv" --version)" = "$("$cli" --version | sed 's/^odufinder /odufinder-server /')" ] ||
  fail "odufinder-server --version: $("$srv" --version)"

"$cli" objects --server "$S" --json | grep '"label": "starry_night"' > /dev/null || fail "objects"
"$cli" views box --server "$S" --json > "$work/views.json"
view=$(grep -o '"view_id": [0-9]*' "$work/views.json" | head -1 | grep -o '[0-9]*')
[ -n "$view" ] || fail "views box: $(cat "$work/views.json")"
"$cli" stats --server "$S" --json | grep '"views": 6' > /dev/null || fail "stats"
"$cli" backup backup.db --server "$S" --json | grep '"bytes"' > /dev/null || fail "backup"
[ -s "$work/backups/backup.db" ] || fail "backup file missing"
set +e
"$cli" backup backup.db --server "$S" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 6 ] || fail "backup over an existing file exited $rc (want 6 ALREADY_EXISTS)"
set +e
"$cli" backup "$work/elsewhere.db" --server "$S" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 3 ] && grep -q "file name inside the server's --backup-dir" "$work/err" \
  || fail "backup to a path exited $rc: $(cat "$work/err")"
[ ! -e "$work/elsewhere.db" ] || fail "a backup was written outside the backup folder"
"$cli" delete-view "$view" --server "$S" | grep -q "and its object" || fail "delete-view"
"$cli" delete-object baboon --server "$S" --json | grep -E '"views_deleted": ?1' > /dev/null || fail "delete-object"

# Bad input: exit code = gRPC status, message says what was wrong.
head -c 3000 /dev/urandom > "$work/garbage.jpg"
set +e
"$cli" add-view thing "$work/garbage.jpg" --server "$S" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 3 ] || fail "garbage image exited $rc (want 3)"
grep -q "neither JPEG nor PNG" "$work/err" || fail "garbage message: $(cat "$work/err")"
set +e
"$cli" add-view "" "$samples/box.png" --server "$S" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 3 ] || fail "empty label exited $rc"
set +e
"$cli" views no-such-object --server "$S" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 5 ] || fail "unknown object exited $rc (want 5)"

stop_server
# A stopped server: UNAVAILABLE (14) with the address in the message.
set +e
"$cli" stats --server "$S" --deadline 2 2> "$work/err"; rc=$?
set -e
[ "$rc" = 14 ] || fail "stopped server exited $rc (want 14)"
grep -q "$S" "$work/err" || fail "message does not name the address: $(cat "$work/err")"

if [ -n "$data" ] && [ -f "$data/mosd/test/test0.pcd" ]; then
  "$cli" rois "$data/mosd/test/test0.pcd" --json --annotate "$work/rois.jpg" > "$work/rois.json" ||
    fail "rois exited $?"
  grep -q '"width"' "$work/rois.json" || fail "rois found nothing: $(head -c 300 "$work/rois.json")"
  [ -s "$work/rois.jpg" ] || fail "rois: no annotated image"
  set +e
  "$cli" rois "$data/mosd/test/test0.pcd" --intrinsics 1,2,3 2> "$work/err"; rc=$?
  set -e
  [ "$rc" = 3 ] && grep -q "fx,fy,cx,cy" "$work/err" || fail "bad intrinsics exited $rc"
  # The concave-crease cut (issue 11) separates test44's touching objects: more ROIs than with
  # the cut off; an angle out of range is refused naming the option.
  with=$("$cli" rois "$data/mosd/test/test44.pcd" --json | grep -c '"width"')
  without=$("$cli" rois "$data/mosd/test/test44.pcd" --json --crease-angle 0 | grep -c '"width"')
  [ "$with" -gt "$without" ] || fail "crease cut: $with ROIs with it, $without without"
  set +e
  "$cli" rois "$data/mosd/test/test44.pcd" --crease-angle 200 2> "$work/err"; rc=$?
  set -e
  [ "$rc" = 3 ] && grep -q "crease_angle_deg" "$work/err" || fail "bad crease angle exited $rc: $(cat "$work/err")"
fi

if [ -n "$data" ] && [ -f "$data/smvs-dvd/catalog.tsv" ]; then
  d="$data/smvs-dvd"
  { head -1 "$d/catalog.tsv"; sed -n '2,16p' "$d/catalog.tsv" | sed "s|^|$d/|"; } > "$work/smvs-cat.tsv"
  labels=$(sed -n '2,16p' "$d/catalog.tsv" | cut -f2 | paste -sd'|')
  { head -1 "$d/queries.tsv"; tail -n +2 "$d/queries.tsv" | grep -E "	($labels)\$" | sed "s|^|$d/|"; } \
    > "$work/smvs-q.tsv"
  start_server smvs.db
  "$cli" import "$work/smvs-cat.tsv" --server "$S" > /dev/null || fail "smvs import"
  "$cli" retrain --wait --server "$S" > /dev/null || fail "smvs retrain"
  q1=$(sed -n 2p "$work/smvs-q.tsv" | cut -f1)
  "$cli" recognize --server "$S" "$q1" --json > "$work/smvs-r.json" || fail "smvs recognize exited $?"
  grep -q '"label": "dvd-001"' "$work/smvs-r.json" || fail "smvs recognize: $(head -c 300 "$work/smvs-r.json")"
  "$cli" eval --server "$S" --queries "$work/smvs-q.tsv" --report "$work/smvs.json" > "$work/smvs.txt"
  cat "$work/smvs.txt"
  python3 -c "import json,sys; r=json.load(open('$work/smvs.json'))['recall_at_1']; sys.exit(0 if r>=0.9 else 1)" \
    || fail "smvs subset recall@1 below 0.9: $(cat "$work/smvs.txt")"
  stop_server
else
  echo "smvs-dvd part skipped: no ../shared/data (or \$ODU_DATA)"
fi
# Trust: a TLS server with a tokens file made by `token new`.
"$cli" token new --name ops --role admin > "$work/ops.out" || fail "token new"
[ "$(wc -l < "$work/ops.out")" = 2 ] || fail "token new: $(cat "$work/ops.out")"
head -1 "$work/ops.out" > "$work/ops.token"
"$cli" token new --name cam-7 --role reader > "$work/cam.out"
tail -n 1 -q "$work/ops.out" "$work/cam.out" > "$work/tokens.tsv"
grep -q "$(head -1 "$work/ops.out")" "$work/tokens.tsv" && fail "the tokens file holds a token"
set +e
"$cli" token new --name "bad name" --role admin 2> "$work/err"; rc=$?
set -e
[ "$rc" = 3 ] || fail "token new with a bad name exited $rc"
bash "$(dirname "$0")/../scripts/make-certs.sh" "$work/certs" > /dev/null || fail "make-certs.sh"
set +e
"$srv" --listen 0.0.0.0:0 --db "$work/open.db" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 2 ] && grep -q -- "--insecure" "$work/err" || fail "plaintext on 0.0.0.0 exited $rc"
start_server tls.db --tls-cert "$work/certs/server.pem" --tls-key "$work/certs/server.key" \
  --auth-tokens "$work/tokens.tsv"
tls=(--tls-ca "$work/certs/ca.pem")
set +e
"$cli" stats --server "$S" "${tls[@]}" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 16 ] && grep -q "needs a bearer token" "$work/err" || fail "no token exited $rc"
"$cli" stats --server "$S" "${tls[@]}" --token-file "$work/ops.token" | grep -q "ops: 1 calls" \
  || fail "stats with --token-file"
set +e
ODUFINDER_TOKEN=$(head -1 "$work/cam.out") "$cli" delete-object x --server "$S" "${tls[@]}" \
  2> "$work/err"; rc=$?
set -e
[ "$rc" = 7 ] && grep -q "needs role admin; cam-7 has role reader" "$work/err" \
  || fail "a reader's delete-object exited $rc: $(cat "$work/err")"
set +e
"$cli" stats --server "$S" --deadline 2 --token-file "$work/ops.token" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 14 ] || fail "plaintext to a TLS server exited $rc"
set +e
"$cli" stats --server "10.0.0.1:50051" --token-file "$work/ops.token" 2> "$work/err"; rc=$?
set -e
[ "$rc" = 3 ] && grep -q "refusing to send a token in plaintext" "$work/err" \
  || fail "a token in plaintext beyond loopback exited $rc"
stop_server
echo "cli online end to end: ok"
