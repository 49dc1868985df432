// Who a caller is and what it may do: bearer tokens checked against a file of SHA-256 hashes,
// client-certificate names, and the roles reader < robot < admin (docs/SECURITY.md). No gRPC
// here, so that its unit test runs under the asan preset without the generated code.
//
// The tokens file (--auth-tokens): one identity a line, three fields separated by one TAB:
//   NAME  ROLE  SHA256     a bearer token whose lowercase hex SHA-256 is SHA256
//   NAME  ROLE  x509       a client certificate (mTLS) whose subject common name is NAME
// NAME is 1..64 bytes of [A-Za-z0-9._@-], ROLE is reader, robot or admin; `#` starts a comment
// (to the end of the line), blank lines are skipped. A name appears once. The file holds
// hashes, never tokens: reading it does not let anyone call the server.
#pragma once

#include <chrono>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "absl/status/statusor.h"
#include "odu/core/mutex.h"

namespace odu::server {

enum class Role : int { kReader = 0, kRobot = 1, kAdmin = 2 };
const char* RoleName(Role role);
std::optional<Role> ParseRole(std::string_view name);

// The role each method of odufinder.v1.Odufinder needs (by its short name, e.g. "AddView");
// nullopt for a name that is not a method. Health is not here: it needs none.
std::optional<Role> RequiredRole(std::string_view method);

struct Identity {
  std::string name;  // the tokens file's NAME; "anonymous" without --auth-tokens
  Role role = Role::kAdmin;
  std::string via;  // "token", "certificate" or "none" (no --auth-tokens)
};

// The token of an `authorization` metadata value "Bearer TOKEN" (the scheme's case ignored, as
// RFC 7235 says); nullopt when the value is not of that form or the token is empty.
std::optional<std::string_view> BearerToken(std::string_view authorization);

// A name of the tokens file: 1..64 bytes of [A-Za-z0-9._@-].
absl::Status CheckIdentityName(std::string_view name);

// Secrets compared in constant time (CRYPTO_memcmp): false when the lengths differ.
bool SameSecret(std::string_view a, std::string_view b);

// What tells that a file was replaced or edited: its size, modification time and inode (a
// renamed file and a Kubernetes secret's symlink swap both change it). The tokens file and the
// HTTP listener's TLS files are re-read when theirs changes.
struct FileStamp {
  int64_t size = -1, mtime_ns = -1;
  uint64_t inode = 0;
  bool operator==(const FileStamp&) const = default;
};
// NOT_FOUND naming `what` and the path when the file cannot be stat'ed.
absl::StatusOr<FileStamp> FileStampOf(const std::string& path, std::string_view what);

// The metadata by which the server's HTTP listener (http_api.h) tells the service, over the
// in-process channel, the common name of the client certificate it verified: "SECRET NAME",
// believed only with ServiceOptions::in_process_secret.
inline constexpr char kHttpCertificateMetadata[] = "odu-http-client-certificate";

class TokenTable {
 public:
  // Parses the text of a tokens file; INVALID_ARGUMENT naming `source`, the line and what is
  // wrong with it (the line's content is never echoed: it may hold a token pasted by mistake).
  static absl::StatusOr<TokenTable> Parse(std::string_view text, std::string_view source);

  // The identity of `token`: SHA-256 of the token compared with every entry's hash in constant
  // time (CRYPTO_memcmp, every entry compared, no early exit).
  std::optional<Identity> FindToken(std::string_view token) const;
  // The identity of a client certificate whose common name is `common_name`.
  std::optional<Identity> FindCertificate(std::string_view common_name) const;

  size_t tokens() const { return tokens_.size(); }
  size_t certificates() const { return certificates_.size(); }

 private:
  struct TokenEntry {
    std::string name;
    Role role;
    std::string sha256;  // 64 lowercase hex, as storage::Sha256Hex writes it
  };
  std::vector<TokenEntry> tokens_;
  std::vector<Identity> certificates_;
};

// A tokens file, re-read when it changes. Thread-safe: table() from any thread, Reload() from
// one (the server's main thread, once a second and on SIGHUP).
class TokenFile {
 public:
  // Reads and parses `path`; its error names the file.
  static absl::StatusOr<std::unique_ptr<TokenFile>> Open(const std::string& path);

  std::shared_ptr<const TokenTable> table() const;
  const std::string& path() const { return path_; }

  // Re-reads the file when its size, modification time or inode changed since the last read,
  // or always with `force`. An unreadable or invalid new version keeps the table in use and
  // returns the error (the caller logs it); a good one replaces it. Returns true in *changed
  // when the table was replaced.
  absl::Status Reload(bool force, bool* changed);

 private:
  explicit TokenFile(std::string path) : path_(std::move(path)) {}

  const std::string path_;
  FileStamp stamp_;  // of the version in use (Reload's thread only)
  mutable core::Mutex mu_;
  std::shared_ptr<const TokenTable> table_ ABSL_GUARDED_BY(mu_);
};

// A fresh random token: "odu_" and 43 base64url characters (256 bits from getrandom(2)).
absl::StatusOr<std::string> NewToken();

// The tokens file's line for a token: NAME TAB ROLE TAB sha256(token).
std::string TokenFileLine(std::string_view name, Role role, std::string_view token);

}  // namespace odu::server
