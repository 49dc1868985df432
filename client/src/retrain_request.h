// RetrainOptions -> RetrainRequest, apart so that tests/options_surfaces_test.cc can check it
// sets every field of the request (the client's share of core/model_options.h's contract).
#pragma once

#include "odu/client/client.h"
#include "odufinder/v1/odufinder.pb.h"

namespace odu::client::internal {

odufinder::v1::RetrainRequest RetrainRequestOf(const RetrainOptions& options);

}  // namespace odu::client::internal
