// The manifest of a model as the store keeps it (models.parameters_json): its options, one
// object per option group as core/model_options.h lists them, and its statistics.
#include <nlohmann/json.hpp>
#include <type_traits>

#include "absl/strings/str_cat.h"
#include "odu/core/model_options.h"
#include "odu/library/library.h"

namespace odu::library {
namespace {

// The JSON object holding a field: its group's (created on write), or the top level.
nlohmann::json& Slot(nlohmann::json& j, const core::OptionSpec& spec) {
  return spec.group.empty() ? j : j[std::string(spec.group)];
}

}  // namespace

std::string ModelParametersJson(const core::ModelOptions& o, const ModelInfo& info) {
  nlohmann::json j = nlohmann::json::object();
  core::ForEachModelOption(o, [&j](const core::OptionSpec& spec, const auto& value) {
    Slot(j, spec)[std::string(spec.name)] = value;
  });
  j["stats"] = {{"words", info.words},
                {"views", info.views},
                {"objects", info.objects},
                {"training_descriptors", info.training_descriptors},
                {"build_seconds", info.build_seconds}};
  return j.dump();
}

absl::StatusOr<core::ModelOptions> ParseModelParameters(const std::string& text, ModelInfo* info) {
  nlohmann::json j = nlohmann::json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded() || !j.is_object()) {
    return absl::DataLossError("model parameters are not a JSON object");
  }
  core::ModelOptions o;
  try {
    core::ForEachModelOption(o, [&j](const core::OptionSpec& spec, auto& value) {
      const nlohmann::json& slot = spec.group.empty() ? j : j.at(std::string(spec.group));
      const std::string name(spec.name);
      // A field added after format version 1 is absent from older manifests: its default.
      if (spec.since > 1 && !slot.contains(name)) return;
      value = slot.at(name).get<std::decay_t<decltype(value)>>();
    });
    if (info != nullptr) {
      const nlohmann::json& s = j.at("stats");
      info->branching = o.tree.branching;
      info->levels = o.tree.levels;
      info->seed = o.tree.seed;
      info->words = s.at("words").get<uint64_t>();
      info->views = s.at("views").get<uint64_t>();
      info->objects = s.at("objects").get<uint64_t>();
      info->training_descriptors = s.at("training_descriptors").get<uint64_t>();
      info->build_seconds = s.at("build_seconds").get<double>();
    }
  } catch (const nlohmann::json::exception& e) {
    return absl::DataLossError(absl::StrCat("model parameters: ", e.what()));
  }
  return o;
}

}  // namespace odu::library
