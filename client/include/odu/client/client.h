// The robot-side client of odufinder-server (proto/odufinder/v1/odufinder.proto), without
// gRPC or Protobuf types in this header.
//
// Behaviour suited to robots on Wi-Fi:
//   - every call has a deadline (ClientOptions::deadline_s unless the call sets one);
//   - keepalive pings keep NAT / access-point state alive and detect a dead link;
//   - Recognize and AddView are retried on UNAVAILABLE and CANCELLED (which gRPC gives a call
//     that reaches a server as it shuts down; the client never cancels them itself) with
//     exponential backoff and jitter,
//     within their deadline; AddView is safe to retry because it carries a request_id (chosen
//     once per call, automatically unless given), so a retry never adds a view twice;
//   - every error is an absl::Status whose code is the gRPC code and whose message says what
//     the server said (and, for a connection failure, which address was tried).
//
// Thread safety: a Client may be used from many threads at once (one gRPC channel).
#pragma once

#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"

namespace odu::client {

namespace internal {
struct ChannelAccess;  // client/src/in_process.h: a Client over a given channel (the server's own)
}

struct ClientOptions {
  // HOST:PORT of odufinder-server (HOST alone: port 50051, Client::kDefaultPort); for replicas,
  // HOST:PORT,HOST:PORT,... or dns:///NAME:PORT (a name with one record per replica): calls are
  // spread round-robin, and a replica that is down is passed over (its calls are retried on the
  // others, within max_attempts).
  std::string address = "localhost:50051";
  double deadline_s = 10;          // default per-call deadline (Retrain: none unless set)
  int max_attempts = 4;            // Recognize / AddView (1 = no retry)
  double initial_backoff_s = 0.1;  // doubled per attempt, +-20 % jitter
  double max_backoff_s = 2;
  // How long one connection attempt (TCP + HTTP/2 handshake) may take before it is abandoned.
  // A loaded server or a slow Wi-Fi link needs more than the retry backoff.
  double connect_timeout_s = 5;
  int keepalive_time_ms = 10000;  // ping an idle connection this often
  // and drop the connection when a ping is not answered in time. A synchronous client reads an
  // idle connection only at gRPC's backup poll (every 5 s), so this must be well above 5 s.
  int keepalive_timeout_ms = 20000;
  int max_message_bytes = 16 << 20;  // largest request or response
  // TLS: the PEM root certificates the server's certificate must chain to (the site CA);
  // empty = plaintext, which the server accepts only on loopback unless started --insecure.
  std::string tls_root_certs_pem;
  // mTLS: this client's PEM certificate chain and private key (both or neither; with TLS).
  std::string tls_cert_chain_pem;
  std::string tls_private_key_pem;
  // The name the server's certificate is checked against when it is not the address's host
  // (e.g. an IP address with a certificate for "odufinder.site"). Empty = the host.
  std::string tls_server_name;
  // A bearer token (`odufinder token new`), sent as "authorization: Bearer TOKEN" with every
  // call. Refused (INVALID_ARGUMENT at Connect) without TLS to a non-loopback address: a token
  // in plaintext is anyone's on the network.
  std::string token;
  absl::Status Validate() const;
};

struct Box {
  int x = 0, y = 0, width = 0, height = 0;  // request-image pixels
};

struct Point {
  float x = 0, y = 0;  // request-image pixels
};

// A keypoint of the request image (RecognizeOptions::evidence).
struct Keypoint {
  float x = 0, y = 0;  // request-image pixels
  float size = 0;      // diameter, pixels
};

struct Detection {
  uint64_t object_id = 0;
  std::string label;
  uint64_t view_id = 0;
  double score = 0;       // [0, 2], higher is better
  double confidence = 0;  // calibrated P(correct)
  bool accepted = false;
  int inliers = 0;
  int matches = 0;
  std::optional<Box> box;  // when verified: bounds the matched keypoints
  // When verified: the matched view's corners (its top left, top right, bottom right, bottom
  // left) mapped into the request, the object's quadrilateral outline; empty otherwise.
  std::vector<Point> outline;
  int clusters = 0;
  // With RecognizeOptions::evidence, when verified: indices into Evidence::keypoints of the
  // request keypoints that matched the view (the verified model's inliers).
  std::vector<int> matched_keypoints;
};

// What the recognition saw (RecognizeOptions::evidence).
struct Evidence {
  std::vector<Keypoint> keypoints;
  std::vector<std::vector<int>> clusters;  // indices into keypoints, per cluster
  double radius = 0;                       // the clustering radius, pixels
};

struct StageTimes {
  double decode_ms = 0, features_ms = 0, quantize_ms = 0, cluster_ms = 0, query_ms = 0,
         verify_ms = 0, total_ms = 0;
};

struct Recognition {
  std::vector<Detection> detections;  // best first; accepted before the rest
  bool unknown = true;
  int64_t model_version = 0;
  int num_keypoints = 0;
  int num_clusters = 0;
  StageTimes times;                  // server side
  double round_trip_ms = 0;          // measured here, including retries
  std::optional<Evidence> evidence;  // with RecognizeOptions::evidence
};

struct RecognizeOptions {
  int top_n = 0;  // 0 = server default (10); 1..100
  bool clusters = true;
  bool verify = true;
  std::vector<std::string> scope;  // only these labels
  std::string robot_id;
  double deadline_s = 0;  // 0 = ClientOptions::deadline_s
  // The confidence an object needs to be accepted, [0, 1], this call only; unset = the
  // server's --min-confidence.
  std::optional<double> min_confidence;
  // Ask for the evidence too: keypoints, clusters, each verified detection's matched keypoints
  // (a few hundred points more an answer).
  bool evidence = false;
};

struct AddViewOptions {
  std::string request_id;  // empty = a random UUID made once for this call
  std::string mask_png;    // optional 8-bit PNG, image size, non-zero = ignore
  std::string source;      // e.g. "robot", "catalog"
  std::string robot_id;
  double deadline_s = 0;
};

struct AddViewResult {
  uint64_t view_id = 0;
  uint64_t object_id = 0;
  bool duplicate = false;
  int64_t model_version = 0;
  int num_keypoints = 0;
  std::string request_id;  // the one used
};

// The model options a retrain changes; unset ones keep the current model's. Their meanings,
// defaults and limits are those of the server's core/include/odu/core/model_options.h (the
// server checks them: INVALID_ARGUMENT naming the field).
struct RetrainOptions {
  // Vocabulary tree.
  std::optional<int> branching;  // K
  std::optional<int> levels;     // L
  std::optional<uint64_t> seed;
  std::optional<int> max_iterations;
  // Features.
  std::optional<int> max_image_side;
  std::optional<int> min_image_side;
  std::optional<bool> upsample_first_octave;
  std::optional<double> contrast_threshold;
  std::optional<double> edge_threshold;
  std::optional<int> max_keypoints;
  std::optional<bool> root_sift;
  std::optional<int> extractor;  // 0 = OpenCV's SIFT, 1 = ours (docs/SIFT.md)
  // Index.
  std::optional<double> stop_word_fraction;
  std::optional<double> idf_refresh_fraction;
  std::optional<int> max_training_descriptors;

  double deadline_s = 0;  // 0 = none (a retrain of a big library takes long)
};

struct RetrainProgress {
  std::string phase;
  uint64_t done = 0;
  uint64_t total = 0;
};

struct ModelStats {
  int64_t version = 0;
  int branching = 0, levels = 0;
  uint64_t seed = 0, words = 0, views = 0, objects = 0, training_descriptors = 0;
  std::string sha256;
  int64_t created_at_unix_ms = 0;
  double build_seconds = 0;
};

struct ObjectInfo {
  uint64_t object_id = 0;
  std::string label;
  uint64_t num_views = 0;
  int64_t created_at_unix_ms = 0;
};

struct ViewInfo {
  uint64_t view_id = 0;
  uint64_t object_id = 0;
  std::string label, request_id, source, robot_id;
  int image_width = 0, image_height = 0, num_keypoints = 0;
  int64_t created_at_unix_ms = 0;
};

// A stored view's image, scaled to fit the asked size (GetViewImage).
struct ViewImage {
  std::string jpeg;
  int width = 0, height = 0;                // of `jpeg`
  int stored_width = 0, stored_height = 0;  // of the stored image
};

struct ServerStats {
  uint64_t objects = 0, views = 0, words = 0;
  int64_t model_version = 0;
  uint64_t index_memory_bytes = 0;
  double uptime_seconds = 0;
  bool retrain_running = false;
  RetrainProgress retrain_progress;
  uint64_t recognize_calls = 0, add_view_calls = 0;
  std::map<std::string, uint64_t> calls_by_identity;  // per tokens-file name
  std::map<std::string, uint64_t> calls_by_robot;     // Recognize / AddView per robot_id
};

class Client {
 public:
  // Creates the channel (connection is lazy: the first call connects). INVALID_ARGUMENT for
  // bad options.
  static absl::StatusOr<std::unique_ptr<Client>> Connect(const ClientOptions& options);
  ~Client();

  absl::StatusOr<Recognition> Recognize(std::string_view image,
                                        const RecognizeOptions& options = {});
  // Several images at once, e.g. the ROIs of one frame: up to `max_in_flight` Recognize calls
  // run side by side (a server with one OpenCV thread per call, the default, answers two ROIs
  // in about the time of one on 2 cores). One result per image, in input order, each with its
  // own status; the deadline (and the retries) are per image, as in Recognize. Once an image
  // gets UNAVAILABLE or DEADLINE_EXCEEDED the images not sent yet are not sent and get that
  // code. INVALID_ARGUMENT when max_in_flight is outside 1..kMaxRecognizeInFlight (the
  // server admits 8 Recognize calls at once by default, --max-concurrent-recognize, and
  // refuses more with RESOURCE_EXHAUSTED).
  static constexpr int kMaxRecognizeInFlight = 8;
  static constexpr int kDefaultPort = 50051;  // of an address given without one
  absl::StatusOr<std::vector<absl::StatusOr<Recognition>>> RecognizeAll(
      const std::vector<std::string_view>& images, const RecognizeOptions& options = {},
      int max_in_flight = 2);
  absl::StatusOr<AddViewResult> AddView(const std::string& label, std::string_view image,
                                        const AddViewOptions& options = {});
  // Blocks until the retrain ends; `progress` (optional) gets every progress message.
  // Returns the new model's statistics.
  absl::StatusOr<ModelStats> Retrain(
      const RetrainOptions& options,
      const std::function<void(const RetrainProgress&)>& progress = nullptr);
  // Starts a retrain and returns its first progress message without waiting for the end (the
  // server goes on when the stream is dropped).
  absl::StatusOr<RetrainProgress> StartRetrain(const RetrainOptions& options);
  absl::StatusOr<bool> CancelRetrain();  // false: none was running
  absl::StatusOr<std::vector<ObjectInfo>> ListObjects();
  absl::StatusOr<std::pair<ObjectInfo, std::vector<ViewInfo>>> GetObject(const std::string& label);
  absl::StatusOr<bool> DeleteView(uint64_t view_id);                // true: the object went with it
  absl::StatusOr<uint64_t> DeleteObject(const std::string& label);  // views deleted
  absl::StatusOr<ServerStats> GetStats();
  // A backup of the library written on the SERVER's machine, as file `name` in its
  // --backup-dir (FAILED_PRECONDITION when it has none). Bytes written.
  absl::StatusOr<uint64_t> Backup(const std::string& name);
  // A stored view's image as a JPEG whose longer side is at most `max_side` (16..4096; 0 = 256),
  // e.g. a thumbnail. NOT_FOUND for an unknown view.
  absl::StatusOr<ViewImage> GetViewImage(uint64_t view_id, int max_side = 0);
  // grpc.health.v1: true when SERVING. UNAVAILABLE when the server cannot be reached.
  absl::StatusOr<bool> Health();

  const ClientOptions& options() const;

 private:
  struct Impl;
  friend struct internal::ChannelAccess;
  explicit Client(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

// A random RFC 4122 version-4 UUID ("xxxxxxxx-xxxx-4xxx-yxxx-xxxxxxxxxxxx").
std::string NewRequestId();

}  // namespace odu::client
