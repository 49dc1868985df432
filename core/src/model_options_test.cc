#include "odu/core/model_options.h"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <set>
#include <string>

namespace odu::core {
namespace {

// The feature hashes of libraries made before the options had one home (computed by the
// hand-written FeatureOptions::Hash of commit 5c9d73c): stored features and models carry these,
// so they must never change.
TEST(ModelOptionsTest, FeatureHashesOfExistingLibrariesAreUnchanged) {
  FeatureOptions f;
  EXPECT_EQ(f.Hash(), 1805566534528011355ULL);
  f.max_keypoints = 600;
  f.max_image_side = 640;
  EXPECT_EQ(f.Hash(), 12025959012142164126ULL);
  f.upsample_first_octave = false;
  f.root_sift = false;
  f.contrast_threshold = 0.02;
  f.edge_threshold = 12;
  f.min_image_side = 0;
  EXPECT_EQ(f.Hash(), 7876289697445703167ULL);
}

TEST(ModelOptionsTest, DefaultsAreValidAndTheFormatIsVersionTwo) {
  EXPECT_TRUE(ModelOptions().Validate().ok()) << ModelOptions().Validate();
  EXPECT_EQ(ModelOptionsVersion(), 2);  // 2: features.extractor
}

TEST(ModelOptionsTest, NamesAndFlagsAreUnique) {
  std::set<std::string> paths, flags;
  const ModelOptions defaults;
  ForEachModelOption(defaults, [&](const OptionSpec& spec, const auto&) {
    EXPECT_TRUE(paths.insert(OptionPath(spec)).second) << OptionPath(spec);
    for (std::string_view f : {spec.flag, spec.negation_flag, spec.alias}) {
      if (!f.empty()) {
        EXPECT_TRUE(flags.insert(std::string(f)).second) << f;
      }
    }
    EXPECT_FALSE(spec.help.empty()) << OptionPath(spec);
  });
  EXPECT_EQ(paths.size(), 15u);
}

TEST(ModelOptionsTest, ValidationNamesTheFieldTheValueAndTheLimits) {
  struct Case {
    void (*set)(ModelOptions&);
    std::string message;
  };
  const std::vector<Case> cases = {
      {[](ModelOptions& o) { o.tree.branching = 1; }, "tree.branching is 1, must be in [2, 256]"},
      {[](ModelOptions& o) { o.tree.levels = 11; }, "tree.levels is 11, must be in [1, 10]"},
      {[](ModelOptions& o) { o.features.max_image_side = 10; },
       "features.max_image_side is 10, must be 0 or in [32, 65536]"},
      {[](ModelOptions& o) { o.features.contrast_threshold = 1; },
       "features.contrast_threshold is 1, must be in (0, 1)"},
      {[](ModelOptions& o) { o.features.max_keypoints = -5; },
       "features.max_keypoints is -5, must be in [0, 100000]"},
      {[](ModelOptions& o) { o.index.stop_word_fraction = 0; },
       "index.stop_word_fraction is 0, must be in (0, 1]"},
      {[](ModelOptions& o) { o.index.idf_refresh_fraction = -1; },
       "index.idf_refresh_fraction is -1, must be >= 0"},
      {[](ModelOptions& o) { o.max_training_descriptors = 10; },
       "max_training_descriptors is 10, must be in [1000, 1073741824]"},
      {[](ModelOptions& o) {
         o.features.max_image_side = 300;
         o.features.min_image_side = 400;
       },
       "features.min_image_side 400 exceeds features.max_image_side 300"},
      {[](ModelOptions& o) { o.tree.num_threads = -1; }, "tree.num_threads is -1"},
  };
  for (const Case& c : cases) {
    ModelOptions o;
    c.set(o);
    const absl::Status s = o.Validate();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << c.message;
    EXPECT_NE(s.message().find(c.message), absl::string_view::npos) << s;
  }
  ModelOptions o;
  o.features.max_image_side = 0;  // 0 = never downscale: allowed besides the range
  o.index.idf_refresh_fraction = std::numeric_limits<double>::infinity();  // on demand only
  EXPECT_TRUE(o.Validate().ok()) << o.Validate();
  o.features.contrast_threshold = std::nan("");
  EXPECT_FALSE(o.Validate().ok());
}

}  // namespace
}  // namespace odu::core
