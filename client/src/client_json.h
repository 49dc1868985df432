// The JSON of the client's types: one schema for `odufinder ... --json` against a server and
// on a model file, and for the server's HTTP API (docs/CLI.md, "JSON"). Not installed: the
// installable client's header has no JSON library in it.
#pragma once

#include <nlohmann/json.hpp>
#include <string_view>

#include "odu/client/client.h"

namespace odu::client {

// {"label", "object_id", "view_id", "score", "confidence", "accepted", "inliers", "matches",
//  "clusters" (how many voted for it), "box" {x, y, width, height} and "outline" [[x, y] x 4]
//  when verified, "matched_keypoints" [index...] with evidence}
nlohmann::json DetectionJson(const Detection& d);
// {"image" (null when empty), "unknown", "objects" [DetectionJson...] (best first),
//  "model_version" (null when `model_version_known` is false: a model file has none),
//  "keypoints", "clusters" (how many), "times_ms" {decode, features, quantize, cluster, query,
//  verify, total}, "round_trip_ms" (null when `round_trip` is false), and with evidence
//  "evidence" {"keypoints" [[x, y, size]...], "clusters" [[index...]...], "radius"}}
nlohmann::json RecognitionJson(std::string_view image, const Recognition& r,
                               bool model_version_known = true, bool round_trip = true);
// {"object_id", "label", "views", "created_at_unix_ms"}
nlohmann::json ObjectJson(const ObjectInfo& o);
// {"view_id", "object_id", "label", "source", "request_id", "robot_id", "width", "height",
//  "keypoints", "created_at_unix_ms"}
nlohmann::json ViewJson(const ViewInfo& v);
// {"phase", "done", "total"}
nlohmann::json ProgressJson(const RetrainProgress& p);
// {"version", "branching", "levels", "seed", "words", "views", "objects",
//  "training_descriptors", "sha256", "created_at_unix_ms", "build_seconds"}
nlohmann::json ModelStatsJson(const ModelStats& m);
// {"objects", "views", "words", "model_version", "index_memory_bytes", "uptime_seconds",
//  "retrain_running", "retrain_phase", "retrain_progress" ProgressJson, "recognize_calls",
//  "add_view_calls", "calls_by_identity" {name: n}, "calls_by_robot" {robot: n}}
nlohmann::json StatsJson(const ServerStats& s);
// {"image", "view_id", "object_id", "duplicate", "model_version", "keypoints", "request_id"}
nlohmann::json AddViewJson(std::string_view image, const AddViewResult& r);

}  // namespace odu::client
