#include "odu/core/model_options.h"

#include <algorithm>
#include <cmath>
#include <type_traits>
#include <vector>

#include "absl/strings/str_cat.h"
#include "byte_io.h"

namespace odu::core {
namespace {

std::string Number(double v) {
  if (v == std::floor(v) && std::abs(v) < 1e15) return absl::StrCat(static_cast<int64_t>(v));
  return absl::StrCat(v);
}

std::string Limits(const OptionSpec& spec) {
  std::string range;
  if (spec.max == kNoLimit) {
    range = absl::StrCat(spec.min_exclusive ? "> " : ">= ", Number(spec.min));
  } else {
    range = absl::StrCat("in ", spec.min_exclusive ? "(" : "[", Number(spec.min), ", ",
                         Number(spec.max), spec.max_exclusive ? ")" : "]");
  }
  return spec.zero_means_off ? absl::StrCat("0 or ", range) : range;
}

// The first failing field of `o` under ForEach (a visitor over one struct).
template <typename Options, typename ForEach>
absl::Status CheckAll(const Options& o, ForEach for_each) {
  absl::Status status;
  for_each(o, [&status](const OptionSpec& spec, const auto& value) {
    using T = std::decay_t<decltype(value)>;
    if constexpr (std::is_same_v<T, int> || std::is_same_v<T, double>) {
      if (status.ok()) status = CheckOption(spec, static_cast<double>(value));
    }
  });
  return status;
}

}  // namespace

std::string OptionPath(const OptionSpec& spec) {
  std::string path(spec.group);
  if (!path.empty()) path += ".";
  return path.append(spec.name);
}

absl::Status CheckOption(const OptionSpec& spec, double value) {
  if (spec.min == 0 && spec.max == 0) return absl::OkStatus();  // no limits (bool, seed)
  if (spec.zero_means_off && value == 0) return absl::OkStatus();
  const bool above_min = spec.min_exclusive ? value > spec.min : value >= spec.min;
  const bool below_max = spec.max_exclusive ? value < spec.max : value <= spec.max;
  if (above_min && below_max) return absl::OkStatus();  // false for NaN
  return absl::InvalidArgumentError(
      absl::StrCat(OptionPath(spec), " is ", Number(value), ", must be ", Limits(spec)));
}

std::vector<std::string_view> OptionChoices(const OptionSpec& spec) {
  std::vector<std::string_view> names;
  for (std::string_view rest = spec.choices; !rest.empty();) {
    const size_t comma = rest.find(',');
    names.push_back(rest.substr(0, comma));
    rest = comma == std::string_view::npos ? std::string_view() : rest.substr(comma + 1);
  }
  return names;
}

int ModelOptionsVersion() {
  int version = 1;
  const ModelOptions defaults;
  ForEachModelOption(defaults, [&version](const OptionSpec& spec, const auto&) {
    version = std::max(version, spec.since);
  });
  return version;
}

absl::Status FeatureOptions::Validate() const {
  if (absl::Status s = CheckAll(*this, [](const auto& o, auto&& v) { ForEachFeatureOption(o, v); });
      !s.ok()) {
    return s;
  }
  if (max_image_side > 0 && min_image_side > max_image_side) {
    return absl::InvalidArgumentError(absl::StrCat("features.min_image_side ", min_image_side,
                                                   " exceeds features.max_image_side ",
                                                   max_image_side));
  }
  return absl::OkStatus();
}

uint64_t FeatureOptions::Hash() const {
  // The fields of format version 1 in order, then each later field that differs from its
  // default by name and value: a field added later leaves the hashes of the libraries made
  // before it (with its default) as they were.
  internal::ByteWriter w;
  w.String("odu-sift-v1");
  const FeatureOptions defaults;
  std::vector<double> default_values;
  ForEachFeatureOption(defaults, [&](const OptionSpec&, const auto& value) {
    default_values.push_back(static_cast<double>(value));
  });
  size_t i = 0;
  ForEachFeatureOption(*this, [&](const OptionSpec& spec, const auto& value) {
    const bool differs = static_cast<double>(value) != default_values[i++];
    if (spec.since > 1 && !differs) return;
    if (spec.since > 1) w.String(std::string(spec.name));
    internal::WriteOption(w, value);
  });
  return internal::Fnv1a64(w.data());
}

absl::Status VocabularyTree::Options::Validate() const {
  if (absl::Status s = CheckAll(*this, [](const auto& o, auto&& v) { ForEachTreeOption(o, v); });
      !s.ok()) {
    return s;
  }
  if (num_threads < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("tree.num_threads is ", num_threads, ", must be >= 0 (0 = all cores)"));
  }
  return absl::OkStatus();
}

absl::Status InvertedIndex::Options::Validate() const {
  return CheckAll(*this, [](const auto& o, auto&& v) { ForEachIndexOption(o, v); });
}

absl::Status ModelOptions::Validate() const {
  if (absl::Status s = features.Validate(); !s.ok()) return s;
  if (absl::Status s = tree.Validate(); !s.ok()) return s;
  if (absl::Status s = index.Validate(); !s.ok()) return s;
  return CheckAll(*this, [](const auto& o, auto&& v) {
    ForEachModelOption(o, [&v](const OptionSpec& spec, const auto& value) {
      if (spec.group.empty()) v(spec, value);  // the groups were checked above
    });
  });
}

}  // namespace odu::core
