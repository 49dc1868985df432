// The model options of a RetrainRequest (proto/odufinder/v1/odufinder.proto) onto
// core::ModelOptions, by the names core/model_options.h gives them: tree and top-level fields
// are fields of RetrainRequest itself, feature fields of its `features`, index fields of its
// `index`. Every field there is optional: set ones replace the value, unset ones keep it.
#pragma once

#include "absl/status/status.h"
#include "odu/core/model_options.h"
#include "odufinder/v1/odufinder.pb.h"

namespace odu::server {

// The message that holds the options of `group` ("", "tree", "features", "index") in `req`.
const google::protobuf::Message& RetrainGroup(const odufinder::v1::RetrainRequest& req,
                                              std::string_view group);

// Sets in `options` every option field set in `req`. INTERNAL when a proto field and the option
// of its name disagree in type (a build whose proto and core disagree; the
// options_surfaces test catches it first). Values are not checked here:
// ModelOptions::Validate does that, with the limits of model_options.h.
absl::Status ApplyRetrainRequest(const odufinder::v1::RetrainRequest& req,
                                 core::ModelOptions* options);

}  // namespace odu::server
