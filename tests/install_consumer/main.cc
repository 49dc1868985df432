// Connects to the odufinder-server at argv[1] through the installed client library, asks for
// its health and statistics, and calls into the installed ROI library. Prints one line;
// exit 0 only when everything answered as it should.
#include <cstdio>

#include "odu/client/client.h"
#include "odu/client/roi.h"

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: consumer HOST:PORT\n");
    return 3;
  }
  odu::client::ClientOptions options;
  options.address = argv[1];
  auto client = odu::client::Client::Connect(options);
  if (!client.ok()) {
    std::fprintf(stderr, "connect: %s\n", client.status().ToString().c_str());
    return 1;
  }
  auto serving = (*client)->Health();
  auto stats = (*client)->GetStats();
  if (!serving.ok() || !*serving || !stats.ok()) {
    std::fprintf(stderr, "health/stats failed\n");
    return 1;
  }
  // The ROI library: bad intrinsics and a missing file are refused with the right codes.
  const absl::Status intrinsics = odu::client::Intrinsics{}.Validate();
  const auto pcd = odu::client::LoadPcd("/nonexistent/cloud.pcd");
  if (intrinsics.code() != absl::StatusCode::kInvalidArgument ||
      pcd.status().code() != absl::StatusCode::kNotFound) {
    std::fprintf(stderr, "roi library answered %s / %s\n", intrinsics.ToString().c_str(),
                 pcd.status().ToString().c_str());
    return 1;
  }
  std::printf("SERVING objects=%llu views=%llu\n", static_cast<unsigned long long>(stats->objects),
              static_cast<unsigned long long>(stats->views));
  return 0;
}
