// The options a model is built with, in one place: each field is listed once below with its
// name, limits and meaning (its default is the struct member's initializer), and every other
// place derives from this list or is checked against it by a test that fails when a field is
// added in one place only:
//   - validation (ModelOptions::Validate, FeatureOptions::Validate, VocabularyTree::Options::
//     Validate, InvertedIndex::Options::Validate), with one set of limits;
//   - FeatureOptions::Hash (features only) and the .odumodel format (model_io.cc);
//   - the manifest JSON of a stored model (server/library/src/manifest.cc);
//   - the gRPC RetrainRequest (proto/odufinder/v1/odufinder.proto) and its conversion in the
//     service (server/src/model_options_proto.cc), the client's RetrainOptions, and the flags
//     of `odufinder build|eval|retrain` and `odufinder-server` (tests/options_surfaces_test.cc).
//
// Adding a field: the member (with its default) in its struct, one line in its ForEach*Option
// below with `since` = the next model format version (older files and manifests read as the
// default; the feature hash includes a field added after version 1 only when it differs from
// its default, so existing libraries stay valid), the proto field of the same name, and the
// client's RetrainOptions member; the tests say what is missing.
#pragma once

#include <cstdint>
#include <limits>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/status.h"
#include "odu/core/features.h"
#include "odu/core/inverted_index.h"
#include "odu/core/vocabulary_tree.h"

namespace odu::core {

struct ModelOptions {
  FeatureOptions features;
  VocabularyTree::Options tree;  // num_threads is a run-time setting, not a model option
  InvertedIndex::Options index;
  // At most this many descriptors train the tree (an even, deterministic subsample of all).
  int max_training_descriptors = 2'000'000;
  absl::Status Validate() const;
};

// What is known of one option field. Numeric values must lie in [min, max] (or the open bound
// where *_exclusive), or be 0 when `zero_means_off`.
struct OptionSpec {
  std::string_view group;  // "features", "tree", "index", or "" (ModelOptions itself)
  std::string_view name;   // snake_case: the JSON key in its group, the proto field's name
  std::string_view flag;   // the command-line flag, without its dashes
  std::string_view help;   // for --help: meaning and unit
  double min = 0;
  double max = 0;
  bool min_exclusive = false;
  bool max_exclusive = false;
  bool zero_means_off = false;
  int since = 1;                   // the model format version that added the field
  std::string_view negation_flag;  // booleans that default to true: a flag that turns them off
  std::string_view alias;          // an older name of the flag, still accepted
  // Integer fields that name one of a few choices: their names for 0, 1, ... (comma
  // separated); a flag takes the name or the number.
  std::string_view choices;
};

inline constexpr double kNoLimit = std::numeric_limits<double>::infinity();

// "features.max_image_side" etc.: how messages name a field.
std::string OptionPath(const OptionSpec& spec);
// OK, or INVALID_ARGUMENT naming the field, the value and the limits. Booleans and uint64
// fields (seeds) have no limits.
absl::Status CheckOption(const OptionSpec& spec, double value);
// The model format version: the largest `since` of any field.
int ModelOptionsVersion();
// A choice field's names for its values 0, 1, ... (`spec.choices` split at the commas); empty
// for the other fields.
std::vector<std::string_view> OptionChoices(const OptionSpec& spec);

// Calls v(spec, field) for each field of the struct, in the model format's order; `field` is a
// reference to an int, uint64_t, double or bool member. Works on const and mutable structs.
template <typename Features, typename Visitor>
void ForEachFeatureOption(Features& f, Visitor&& v) {
  v(OptionSpec{.group = "features",
               .name = "max_image_side",
               .flag = "max-side",
               .help = "images are downscaled to this longer side, px (0 = never)",
               .min = 32,
               .max = 1 << 16,
               .zero_means_off = true},
    f.max_image_side);
  v(OptionSpec{.group = "features",
               .name = "min_image_side",
               .flag = "min-side",
               .help = "smaller images are upscaled to this longer side, px (0 = never)",
               .min = 0,
               .max = 4096},
    f.min_image_side);
  v(OptionSpec{.group = "features",
               .name = "upsample_first_octave",
               .flag = "upsample-first-octave",
               .help = "SIFT's doubled first octave (off: about 4x faster, fewer small features)",
               .negation_flag = "no-upsample"},
    f.upsample_first_octave);
  v(OptionSpec{.group = "features",
               .name = "contrast_threshold",
               .flag = "contrast",
               .help = "SIFT contrast threshold (cv::SIFT contrastThreshold)",
               .min = 0,
               .max = 1,
               .min_exclusive = true,
               .max_exclusive = true},
    f.contrast_threshold);
  v(OptionSpec{.group = "features",
               .name = "edge_threshold",
               .flag = "edge-threshold",
               .help = "SIFT edge threshold (cv::SIFT edgeThreshold)",
               .min = 1,
               .max = 100,
               .min_exclusive = true,
               .max_exclusive = true},
    f.edge_threshold);
  v(OptionSpec{.group = "features",
               .name = "max_keypoints",
               .flag = "max-keypoints",
               .help = "strongest keypoints kept per image (0 = all)",
               .min = 0,
               .max = 100'000},
    f.max_keypoints);
  v(OptionSpec{.group = "features",
               .name = "root_sift",
               .flag = "root-sift",
               .help = "RootSIFT descriptors (off: plain SIFT)",
               .negation_flag = "no-rootsift"},
    f.root_sift);
  v(OptionSpec{.group = "features",
               .name = "extractor",
               .flag = "extractor",
               .help = "the SIFT: opencv (cv::SIFT) or ours (docs/SIFT.md); 0 or 1",
               .min = 0,
               .max = 1,
               .since = 2,
               .choices = "opencv,ours"},
    f.extractor);
}

template <typename Tree, typename Visitor>
void ForEachTreeOption(Tree& t, Visitor&& v) {
  v(OptionSpec{.group = "tree",
               .name = "branching",
               .flag = "branching",
               .help = "vocabulary tree branching factor K",
               .min = 2,
               .max = 256,
               .alias = "k"},
    t.branching);
  v(OptionSpec{.group = "tree",
               .name = "levels",
               .flag = "levels",
               .help = "vocabulary tree depth L (K^L words at most)",
               .min = 1,
               .max = 10},
    t.levels);
  v(OptionSpec{.group = "tree",
               .name = "seed",
               .flag = "seed",
               .help = "k-means++ seed (equal seeds and views give a bit-identical tree)"},
    t.seed);
  v(OptionSpec{.group = "tree",
               .name = "max_iterations",
               .flag = "max-iterations",
               .help = "Lloyd iterations per tree node (stops early when stable)",
               .min = 1,
               .max = 1000,
               .alias = "iterations"},
    t.max_iterations);
}

template <typename Index, typename Visitor>
void ForEachIndexOption(Index& i, Visitor&& v) {
  v(OptionSpec{.group = "index",
               .name = "stop_word_fraction",
               .flag = "stop-word-fraction",
               .help = "words in more than this fraction of the views are ignored (1 = none)",
               .min = 0,
               .max = 1,
               .min_exclusive = true},
    i.stop_word_fraction);
  v(OptionSpec{.group = "index",
               .name = "idf_refresh_fraction",
               .flag = "idf-refresh-fraction",
               .help = "the IDF table is refreshed when the library grew by this fraction",
               .min = 0,
               .max = kNoLimit},
    i.idf_refresh_fraction);
}

template <typename Model, typename Visitor>
void ForEachModelOption(Model& m, Visitor&& v) {
  ForEachFeatureOption(m.features, v);
  ForEachTreeOption(m.tree, v);
  ForEachIndexOption(m.index, v);
  v(OptionSpec{.group = "",
               .name = "max_training_descriptors",
               .flag = "max-training-descriptors",
               .help = "descriptors the tree is trained on at most (an even subsample)",
               .min = 1000,
               .max = 1 << 30},
    m.max_training_descriptors);
}

}  // namespace odu::core
