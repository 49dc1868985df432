#include "client_json.h"

#include <string>

namespace odu::client {

nlohmann::json DetectionJson(const Detection& d) {
  nlohmann::json j = {
      {"label", d.label},     {"object_id", d.object_id},   {"view_id", d.view_id},
      {"score", d.score},     {"confidence", d.confidence}, {"accepted", d.accepted},
      {"inliers", d.inliers}, {"matches", d.matches},       {"clusters", d.clusters}};
  if (d.box) {
    j["box"] = {
        {"x", d.box->x}, {"y", d.box->y}, {"width", d.box->width}, {"height", d.box->height}};
  }
  if (!d.outline.empty()) {
    nlohmann::json outline = nlohmann::json::array();
    for (const Point& p : d.outline) outline.push_back({p.x, p.y});
    j["outline"] = outline;
  }
  if (!d.matched_keypoints.empty()) j["matched_keypoints"] = d.matched_keypoints;
  return j;
}

nlohmann::json RecognitionJson(std::string_view image, const Recognition& r,
                               bool model_version_known, bool round_trip) {
  nlohmann::json objects = nlohmann::json::array();
  for (const Detection& d : r.detections) objects.push_back(DetectionJson(d));
  nlohmann::json j = {
      {"image", image.empty() ? nlohmann::json() : nlohmann::json(std::string(image))},
      {"unknown", r.unknown},
      {"objects", objects},
      {"model_version", model_version_known ? nlohmann::json(r.model_version) : nlohmann::json()},
      {"keypoints", r.num_keypoints},
      {"clusters", r.num_clusters},
      {"times_ms",
       {{"decode", r.times.decode_ms},
        {"features", r.times.features_ms},
        {"quantize", r.times.quantize_ms},
        {"cluster", r.times.cluster_ms},
        {"query", r.times.query_ms},
        {"verify", r.times.verify_ms},
        {"total", r.times.total_ms}}},
      {"round_trip_ms", round_trip ? nlohmann::json(r.round_trip_ms) : nlohmann::json()}};
  if (r.evidence) {
    nlohmann::json keypoints = nlohmann::json::array();
    for (const Keypoint& k : r.evidence->keypoints) keypoints.push_back({k.x, k.y, k.size});
    j["evidence"] = {{"keypoints", keypoints},
                     {"clusters", r.evidence->clusters},
                     {"radius", r.evidence->radius}};
  }
  return j;
}

nlohmann::json ObjectJson(const ObjectInfo& o) {
  return {{"object_id", o.object_id},
          {"label", o.label},
          {"views", o.num_views},
          {"created_at_unix_ms", o.created_at_unix_ms}};
}

nlohmann::json ViewJson(const ViewInfo& v) {
  return {{"view_id", v.view_id},
          {"object_id", v.object_id},
          {"label", v.label},
          {"source", v.source},
          {"request_id", v.request_id},
          {"robot_id", v.robot_id},
          {"width", v.image_width},
          {"height", v.image_height},
          {"keypoints", v.num_keypoints},
          {"created_at_unix_ms", v.created_at_unix_ms}};
}

nlohmann::json ProgressJson(const RetrainProgress& p) {
  return {{"phase", p.phase}, {"done", p.done}, {"total", p.total}};
}

nlohmann::json ModelStatsJson(const ModelStats& m) {
  return {{"version", m.version},
          {"branching", m.branching},
          {"levels", m.levels},
          {"seed", m.seed},
          {"words", m.words},
          {"views", m.views},
          {"objects", m.objects},
          {"training_descriptors", m.training_descriptors},
          {"sha256", m.sha256},
          {"created_at_unix_ms", m.created_at_unix_ms},
          {"build_seconds", m.build_seconds}};
}

nlohmann::json StatsJson(const ServerStats& s) {
  return {{"objects", s.objects},
          {"views", s.views},
          {"words", s.words},
          {"model_version", s.model_version},
          {"index_memory_bytes", s.index_memory_bytes},
          {"uptime_seconds", s.uptime_seconds},
          {"retrain_running", s.retrain_running},
          {"retrain_phase", s.retrain_progress.phase},
          {"retrain_progress", ProgressJson(s.retrain_progress)},
          {"recognize_calls", s.recognize_calls},
          {"add_view_calls", s.add_view_calls},
          {"calls_by_identity", s.calls_by_identity},
          {"calls_by_robot", s.calls_by_robot}};
}

nlohmann::json AddViewJson(std::string_view image, const AddViewResult& r) {
  return {{"image", image.empty() ? nlohmann::json() : nlohmann::json(std::string(image))},
          {"view_id", r.view_id},
          {"object_id", r.object_id},
          {"duplicate", r.duplicate},
          {"model_version", r.model_version},
          {"keypoints", r.num_keypoints},
          {"request_id", r.request_id}};
}

}  // namespace odu::client
