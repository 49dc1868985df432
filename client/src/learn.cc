#include "odu/client/learn.h"

#include <map>

#include "absl/strings/str_cat.h"

namespace odu::client {

size_t LearnReport::added() const {
  size_t n = 0;
  for (const LearnedView& v : views) n += v.status.ok() && !v.duplicate ? 1 : 0;
  return n;
}

absl::StatusOr<LearnReport> LearnObjectInHand(Client& client,
                                              const std::vector<CapturedView>& views,
                                              const std::string& new_label,
                                              const LearnOptions& options) {
  if (views.empty()) return absl::InvalidArgumentError("no captured views to learn from");
  LearnReport report;
  report.views.resize(views.size());
  std::map<std::string, int> votes;
  bool no_model = false;
  for (size_t i = 0; i < views.size(); ++i) {
    report.views[i].index = i;
    RecognizeOptions ro;
    ro.top_n = 1;
    ro.robot_id = options.robot_id;
    absl::StatusOr<Recognition> r = client.Recognize(views[i].image, ro);
    if (absl::IsFailedPrecondition(r.status())) {
      no_model = true;  // no model trained yet: nothing can match
      break;
    }
    if (!r.ok()) {
      return absl::Status(r.status().code(), absl::StrCat("recognizing captured view ", i, ": ",
                                                          std::string(r.status().message())));
    }
    if (!r->unknown && !r->detections.empty() && r->detections[0].accepted) {
      report.views[i].recognized_as = r->detections[0].label;
      report.views[i].confidence = r->detections[0].confidence;
      ++votes[r->detections[0].label];
    }
  }
  if (!votes.empty()) {
    auto best = votes.begin();
    for (auto it = votes.begin(); it != votes.end(); ++it) {
      if (it->second > best->second) best = it;
    }
    report.label = best->first;
    report.existing_object = true;
    report.reason = absl::StrCat(best->second, " of ", views.size(), " views were recognized as \"",
                                 best->first, "\": extending that object");
  } else {
    if (new_label.empty()) {
      return absl::InvalidArgumentError(
          "no view matched an existing object and no label for a new one was given");
    }
    report.label = new_label;
    report.reason = no_model ? "the library has no model yet: adding as a new object"
                             : "no view matched an existing object: adding as a new object";
  }
  for (size_t i = 0; i < views.size(); ++i) {
    AddViewOptions ao;
    ao.mask_png = views[i].mask_png;
    ao.source = options.source;
    ao.robot_id = options.robot_id;
    absl::StatusOr<AddViewResult> a = client.AddView(report.label, views[i].image, ao);
    if (a.ok()) {
      report.views[i].view_id = a->view_id;
      report.views[i].duplicate = a->duplicate;
    } else {
      report.views[i].status = a.status();
    }
  }
  return report;
}

}  // namespace odu::client
