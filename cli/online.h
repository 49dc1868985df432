// The online half of `odufinder`: commands that talk to odufinder-server through the client
// library (client/include/odu/client/client.h).
#pragma once

#include <CLI/CLI.hpp>
#include <string>
#include <vector>

#include "odu/client/client.h"
#include "odu/core/model_options_flags.h"

namespace odu::cli {

struct OnlineFlags {
  std::string server = "localhost:50051";
  // Transport and identity (docs/SECURITY.md): PEM files, and the token's file.
  std::string tls_ca, tls_cert, tls_key, tls_server_name;
  std::string token_file;
  bool json = false;
  double deadline_s = 30;
  // import
  std::string import_source;
  int import_threads = 2;
  // add-view
  std::string label;
  std::vector<std::string> images;
  std::string mask;
  std::string request_id;
  // retrain
  bool wait = false;
  // Every model option is a flag (core/model_options_flags.h); only those given are sent.
  core::ModelOptions retrain_values;
  core::ModelOptionFlags retrain_flags;
  // views / delete
  std::string target;
  uint64_t view_id = 0;
  std::string backup_path;
};

// --tls-ca, --tls-cert, --tls-key, --tls-server-name and --token-file on `c`, every command
// that talks to the server.
void AddConnectionFlags(CLI::App* c, OnlineFlags& f);

// The flags every command that talks to a server shares, on `app` itself so that they may
// come before the command (`odufinder --server H:P import ...`) as well as after it: --server,
// --json, --deadline and the connection flags. Returns their names.
std::vector<std::string> AddSharedFlags(CLI::App& app, OnlineFlags& f);

// The client options of the flags: the PEM files and the token read (the token from
// --token-file, its trailing newline dropped, else from $ODUFINDER_TOKEN); an error names the
// file that cannot be read.
absl::StatusOr<client::ClientOptions> ClientOptionsFrom(const OnlineFlags& f);

// Registers import, add-view, retrain, cancel-retrain, objects, views, delete-view,
// delete-object, stats, backup and health on `app`; returns them for dispatch.
std::vector<CLI::App*> AddOnlineCommands(CLI::App& app, OnlineFlags& flags);

// The options of `retrain` that were given on the command line, as the client sends them.
client::RetrainOptions RetrainOptionsFrom(const core::ModelOptions& values,
                                          const core::ModelOptionFlags& given);

// Runs the online command that was parsed; the exit status (0, or the gRPC status code).
int RunOnline(const CLI::App& command, const OnlineFlags& flags);

// `recognize IMAGE...` against the server (no --model), in_flight images at a time
// (Client::RecognizeAll: every image is sent unless the link goes down); the output stops at
// the first image that failed, whose error is the exit status. --annotate draws boxes and labels.
// `options` carries the recognizer flags the service takes per call (--top-n, --no-clusters,
// --no-verify, --min-confidence).
int RecognizeOnline(const OnlineFlags& flags, const std::vector<std::string>& images,
                    const std::string& annotate, const client::RecognizeOptions& options,
                    int in_flight);
// `eval --queries Q` against the server; prints the same report as the offline eval (JSON with
// flags.json; also written to `report_path` when given). Each query is sent with `options` (its
// top_n raised to at least 5 for the report's recall@5).
int EvalOnline(const OnlineFlags& flags, const std::string& queries_path,
               const std::string& report_path, bool with_outcomes, int threads,
               const client::RecognizeOptions& options);

}  // namespace odu::cli
