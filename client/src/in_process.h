// A Client over a channel its caller made, for the server's own HTTP gateway: it calls the
// gRPC service through grpc::Server::InProcessChannel, so that every HTTP request passes the
// same checks, roles, limits and logs as a gRPC call. Not installed.
#pragma once

#include <grpcpp/channel.h>

#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "odu/client/client.h"

namespace odu::client::internal {

struct ChannelAccess {
  // `options.token` (when set) goes with every call as "Bearer TOKEN", and so does each of
  // `metadata` (lowercase keys, printable ASCII values); `options.address` names the channel in
  // error messages. The TLS and address options are not used: the channel is made already.
  static std::unique_ptr<Client> Over(
      std::shared_ptr<grpc::Channel> channel, const ClientOptions& options,
      std::vector<std::pair<std::string, std::string>> metadata = {});
};

}  // namespace odu::client::internal
