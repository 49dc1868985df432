#include "model_options_proto.h"

#include <string>
#include <type_traits>

#include "absl/strings/str_cat.h"

namespace odu::server {

namespace pb = google::protobuf;

const pb::Message& RetrainGroup(const odufinder::v1::RetrainRequest& req, std::string_view group) {
  if (group == "features") return req.features();
  if (group == "index") return req.index();
  return req;  // "tree" and the top level
}

absl::Status ApplyRetrainRequest(const odufinder::v1::RetrainRequest& req,
                                 core::ModelOptions* options) {
  absl::Status status;
  core::ForEachModelOption(*options, [&](const core::OptionSpec& spec, auto& value) {
    const pb::Message& m = RetrainGroup(req, spec.group);
    const pb::FieldDescriptor* f = m.GetDescriptor()->FindFieldByName(std::string(spec.name));
    if (f == nullptr || !status.ok()) return;
    const pb::Reflection* r = m.GetReflection();
    if (!r->HasField(m, f)) return;
    using T = std::decay_t<decltype(value)>;
    pb::FieldDescriptor::CppType want;
    if constexpr (std::is_same_v<T, int>) {
      want = pb::FieldDescriptor::CPPTYPE_INT32;
    } else if constexpr (std::is_same_v<T, uint64_t>) {
      want = pb::FieldDescriptor::CPPTYPE_UINT64;
    } else if constexpr (std::is_same_v<T, double>) {
      want = pb::FieldDescriptor::CPPTYPE_DOUBLE;
    } else {
      static_assert(std::is_same_v<T, bool>);
      want = pb::FieldDescriptor::CPPTYPE_BOOL;
    }
    if (f->cpp_type() != want) {
      status = absl::InternalError(absl::StrCat("RetrainRequest field ", f->full_name(), " is ",
                                                f->cpp_type_name(), ", option ",
                                                core::OptionPath(spec), " is not"));
      return;
    }
    if constexpr (std::is_same_v<T, int>) {
      value = r->GetInt32(m, f);
    } else if constexpr (std::is_same_v<T, uint64_t>) {
      value = r->GetUInt64(m, f);
    } else if constexpr (std::is_same_v<T, double>) {
      value = r->GetDouble(m, f);
    } else {
      value = r->GetBool(m, f);
    }
  });
  return status;
}

}  // namespace odu::server
