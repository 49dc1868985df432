// Every place a model option appears agrees with its one home, core/model_options.h: the
// RetrainRequest proto (both ways, with types), the service's conversion, the client's
// RetrainOptions, the CLI's retrain flags, the flags of every program, the manifest JSON and
// the model file. A field added in one place only fails here, saying where it is missing.
#include <gtest/gtest.h>

#include <cctype>
#include <cmath>
#include <set>
#include <string>
#include <type_traits>
#include <vector>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "model_options_proto.h"
#include "odu/core/model_io.h"
#include "odu/core/model_options.h"
#include "odu/core/model_options_flags.h"
#include "odu/library/library.h"
#include "online.h"
#include "retrain_request.h"
#include "test_support.h"

namespace odu {
namespace {

namespace pb = google::protobuf;
namespace v1 = odufinder::v1;
using core::OptionSpec;

// A valid value of the field other than its default (the default + 1, halved or doubled to stay
// in range; booleans flipped), as a double.
template <typename T>
double OtherValue(const OptionSpec& spec, const T& value) {
  if constexpr (std::is_same_v<T, bool>) {
    return value ? 0 : 1;
  } else {
    const double d = static_cast<double>(value);
    for (double candidate : {d + 1, d / 2, d * 2, d - 1, spec.min + 1, (spec.min + spec.max) / 2}) {
      if (std::is_same_v<T, int> && candidate != std::floor(candidate)) continue;
      if (candidate != d && core::CheckOption(spec, candidate).ok()) return candidate;
    }
    ADD_FAILURE() << "no other valid value for " << core::OptionPath(spec);
    return d;
  }
}

// Every option's path and a different valid value.
struct Change {
  std::string path;
  double value;
};
std::vector<Change> Changes() {
  std::vector<Change> out;
  const core::ModelOptions defaults;
  core::ForEachModelOption(defaults, [&](const OptionSpec& spec, const auto& value) {
    out.push_back({core::OptionPath(spec), OtherValue(spec, value)});
  });
  return out;
}

// path -> value of every field of `o`.
std::map<std::string, double> Values(const core::ModelOptions& o) {
  std::map<std::string, double> out;
  core::ForEachModelOption(o, [&](const OptionSpec& spec, const auto& value) {
    out[core::OptionPath(spec)] = static_cast<double>(value);
  });
  return out;
}

const pb::FieldDescriptor* ProtoField(const v1::RetrainRequest& req, const OptionSpec& spec) {
  return server::RetrainGroup(req, spec.group)
      .GetDescriptor()
      ->FindFieldByName(std::string(spec.name));
}

TEST(OptionsSurfaces, EveryOptionIsAFieldOfTheRetrainRequestOfItsType) {
  const v1::RetrainRequest req;
  const core::ModelOptions defaults;
  core::ForEachModelOption(defaults, [&](const OptionSpec& spec, const auto& value) {
    const pb::FieldDescriptor* f = ProtoField(req, spec);
    ASSERT_NE(f, nullptr) << core::OptionPath(spec) << " is not in RetrainRequest (add it to "
                          << server::RetrainGroup(req, spec.group).GetDescriptor()->full_name()
                          << " in proto/odufinder/v1/odufinder.proto)";
    EXPECT_TRUE(f->has_presence()) << f->full_name() << " must be `optional` (unset = keep)";
    using T = std::decay_t<decltype(value)>;
    const auto want = std::is_same_v<T, int>        ? pb::FieldDescriptor::CPPTYPE_INT32
                      : std::is_same_v<T, uint64_t> ? pb::FieldDescriptor::CPPTYPE_UINT64
                      : std::is_same_v<T, double>   ? pb::FieldDescriptor::CPPTYPE_DOUBLE
                                                    : pb::FieldDescriptor::CPPTYPE_BOOL;
    EXPECT_EQ(f->cpp_type(), want) << f->full_name() << " has the wrong type";
  });
}

TEST(OptionsSurfaces, EveryRetrainRequestFieldIsAnOption) {
  std::set<std::string> options;
  const core::ModelOptions defaults;
  const v1::RetrainRequest req;
  core::ForEachModelOption(defaults, [&](const OptionSpec& spec, const auto&) {
    options.insert(server::RetrainGroup(req, spec.group).GetDescriptor()->full_name() + "." +
                   std::string(spec.name));
  });
  for (const pb::Descriptor* d :
       {v1::RetrainRequest::descriptor(), v1::FeatureOptions::descriptor(),
        v1::IndexOptions::descriptor()}) {
    for (int i = 0; i < d->field_count(); ++i) {
      const pb::FieldDescriptor* f = d->field(i);
      if (f->cpp_type() == pb::FieldDescriptor::CPPTYPE_MESSAGE) continue;  // features, index
      EXPECT_TRUE(options.contains(f->full_name()))
          << f->full_name() << " is no option of core/model_options.h";
    }
  }
}

// A request with every field set, through the service's conversion: every option changes.
TEST(OptionsSurfaces, TheServiceAppliesEveryFieldOfTheRequest) {
  v1::RetrainRequest req;
  const std::vector<Change> changes = Changes();
  const core::ModelOptions defaults;
  size_t i = 0;
  core::ForEachModelOption(defaults, [&](const OptionSpec& spec, const auto& value) {
    const double v = changes[i++].value;
    pb::Message* m = spec.group == "features" ? static_cast<pb::Message*>(req.mutable_features())
                     : spec.group == "index"  ? static_cast<pb::Message*>(req.mutable_index())
                                              : &req;
    const pb::FieldDescriptor* f = ProtoField(req, spec);
    ASSERT_NE(f, nullptr);
    const pb::Reflection* r = m->GetReflection();
    using T = std::decay_t<decltype(value)>;
    if constexpr (std::is_same_v<T, int>) r->SetInt32(m, f, static_cast<int32_t>(v));
    if constexpr (std::is_same_v<T, uint64_t>) r->SetUInt64(m, f, static_cast<uint64_t>(v));
    if constexpr (std::is_same_v<T, double>) r->SetDouble(m, f, v);
    if constexpr (std::is_same_v<T, bool>) r->SetBool(m, f, v != 0);
  });
  core::ModelOptions applied;
  ASSERT_TRUE(server::ApplyRetrainRequest(req, &applied).ok());
  const std::map<std::string, double> got = Values(applied);
  for (const Change& c : changes) EXPECT_EQ(got.at(c.path), c.value) << c.path;
  EXPECT_TRUE(applied.Validate().ok()) << applied.Validate();
  // And an empty request changes nothing.
  core::ModelOptions kept;
  ASSERT_TRUE(server::ApplyRetrainRequest(v1::RetrainRequest(), &kept).ok());
  EXPECT_EQ(Values(kept), Values(defaults));
}

// Whether every scalar field of `m` and of its message fields is set; names the first unset.
::testing::AssertionResult AllSet(const pb::Message& m) {
  const pb::Descriptor* d = m.GetDescriptor();
  for (int i = 0; i < d->field_count(); ++i) {
    const pb::FieldDescriptor* f = d->field(i);
    if (f->cpp_type() == pb::FieldDescriptor::CPPTYPE_MESSAGE) {
      if (auto r = AllSet(m.GetReflection()->GetMessage(m, f)); !r) return r;
    } else if (!m.GetReflection()->HasField(m, f)) {
      return ::testing::AssertionFailure() << f->full_name() << " is never set";
    }
  }
  return ::testing::AssertionSuccess();
}

// The CLI's retrain flags, all given, through the client into the request: every field set,
// to the value given.
TEST(OptionsSurfaces, EveryOptionIsARetrainFlagAndReachesTheRequest) {
  CLI::App app;
  core::ModelOptions values;
  const core::ModelOptionFlags flags = core::AddModelOptionFlags(&app, &values);
  std::vector<std::string> args;
  const std::vector<Change> changes = Changes();
  size_t i = 0;
  core::ForEachModelOption(values, [&](const OptionSpec& spec, const auto& value) {
    const double v = changes[i++].value;
    args.push_back("--" + std::string(spec.flag));
    using T = std::decay_t<decltype(value)>;
    if constexpr (std::is_same_v<T, bool>) {
      args.push_back(v != 0 ? "true" : "false");
    } else if constexpr (std::is_same_v<T, double>) {
      args.push_back(absl::StrCat(v));
    } else {
      args.push_back(absl::StrCat(static_cast<int64_t>(v)));
    }
  });
  std::vector<std::string> reversed(args.rbegin(),
                                    args.rend());  // CLI11 parses a vector back to front
  ASSERT_NO_THROW(app.parse(reversed)) << absl::StrJoin(args, " ");
  const client::RetrainOptions o = cli::RetrainOptionsFrom(values, flags);
  const v1::RetrainRequest req = client::internal::RetrainRequestOf(o);
  EXPECT_TRUE(AllSet(req)) << "the client or cli::RetrainOptionsFrom leaves a field out";
  core::ModelOptions applied;
  ASSERT_TRUE(server::ApplyRetrainRequest(req, &applied).ok());
  const std::map<std::string, double> got = Values(applied);
  for (const Change& c : changes) EXPECT_EQ(got.at(c.path), c.value) << c.path;
  // No flag given: nothing sent.
  CLI::App none;
  core::ModelOptions untouched;
  const core::ModelOptionFlags none_flags = core::AddModelOptionFlags(&none, &untouched);
  ASSERT_NO_THROW(none.parse(std::vector<std::string>{}));
  const v1::RetrainRequest empty =
      client::internal::RetrainRequestOf(cli::RetrainOptionsFrom(untouched, none_flags));
  EXPECT_EQ(empty.ByteSizeLong(), 0u) << empty.ShortDebugString();
}

// A value outside the limits: each program refuses it the way it refuses any bad argument,
// naming the field and its limits.
TEST(OptionsSurfaces, ProgramsRefuseValuesOutsideTheLimitsNamingTheField) {
  int code = -1;
  std::string out = testing::RunCommand(
      std::string(ODU_SERVER_BIN) + " --db /nonexistent/x.db --branching 1 2>&1", &code);
  EXPECT_EQ(code, 2) << out;
  EXPECT_NE(out.find("tree.branching is 1, must be in [2, 256]"), std::string::npos) << out;
  out = testing::RunCommand(
      std::string(ODU_SERVER_BIN) + " --db /nonexistent/x.db --max-side 300 --min-side 400 2>&1",
      &code);
  EXPECT_EQ(code, 2) << out;
  EXPECT_NE(out.find("features.min_image_side 400 exceeds features.max_image_side 300"),
            std::string::npos)
      << out;
}

TEST(OptionsSurfaces, ManifestJsonKeepsEveryOption) {
  core::ModelOptions o;
  const std::vector<Change> changes = Changes();
  size_t i = 0;
  core::ForEachModelOption(o, [&](const OptionSpec&, auto& value) {
    value = static_cast<std::decay_t<decltype(value)>>(changes[i++].value);
  });
  const std::string json = library::ModelParametersJson(o, {});
  absl::StatusOr<core::ModelOptions> back = library::ParseModelParameters(json);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(Values(*back), Values(o)) << json;
}

TEST(OptionsSurfaces, ModelFileKeepsEveryOption) {
  core::ModelOptions o = testing::SmallModelOptions();
  const std::vector<Change> changes = Changes();
  size_t i = 0;
  core::ForEachModelOption(o, [&](const OptionSpec&, auto& value) {
    value = static_cast<std::decay_t<decltype(value)>>(changes[i++].value);
  });
  o.tree.branching = 4;  // small and fast
  o.tree.levels = 2;
  std::unique_ptr<core::Model> model = testing::BuildSampleModel({"graf1.png", "box.png"}, o);
  ASSERT_NE(model, nullptr);
  absl::StatusOr<std::unique_ptr<core::Model>> back =
      core::DeserializeModel(core::SerializeModel(*model));
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ(Values((*back)->options()), Values(o));
}

// Each program lists every option's flag in its --help.
TEST(OptionsSurfaces, EveryProgramHasAFlagForEveryOption) {
  struct Program {
    std::string command;
    std::string help;
  };
  std::vector<Program> programs = {{std::string(ODU_SERVER_BIN) + " --help", ""},
                                   {std::string(ODU_CLI_BIN) + " build --help", ""},
                                   {std::string(ODU_CLI_BIN) + " retrain --help", ""}};
  for (Program& p : programs) {
    int code = -1;
    p.help = testing::RunCommand(p.command + " 2>&1", &code);
    EXPECT_EQ(code, 0) << p.command << ":\n" << p.help;
  }
  const core::ModelOptions defaults;
  // "--flag" as a whole name: not the start of a longer one.
  auto lists = [](const std::string& help, const std::string& flag) {
    for (size_t at = help.find(flag); at != std::string::npos; at = help.find(flag, at + 1)) {
      const char next = at + flag.size() < help.size() ? help[at + flag.size()] : ' ';
      if (!std::isalnum(static_cast<unsigned char>(next)) && next != '-' && next != '_') {
        return true;
      }
    }
    return false;
  };
  core::ForEachModelOption(defaults, [&](const OptionSpec& spec, const auto&) {
    for (const Program& p : programs) {
      EXPECT_TRUE(lists(p.help, "--" + std::string(spec.flag)))
          << p.command << " has no --" << spec.flag << ":\n"
          << p.help;
    }
  });
}

}  // namespace
}  // namespace odu
