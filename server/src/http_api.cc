#include "http_api.h"

#include <httplib.h>
#include <openssl/err.h>
#include <openssl/pem.h>
#include <openssl/ssl.h>
#include <openssl/x509.h>
#include <spdlog/spdlog.h>

#include <array>
#include <chrono>
#include <nlohmann/json.hpp>
#include <optional>
#include <string_view>
#include <tuple>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "auth.h"
#include "client_json.h"
#include "in_process.h"
#include "input_check.h"
#include "log_format.h"
#include "odu/core/address.h"
#include "odu/core/model_options.h"
#include "odu/core/mutex.h"
#include "web_assets.h"

namespace odu::server {
namespace {

using nlohmann::json;

int HttpStatusOf(absl::StatusCode code) {
  switch (code) {
    case absl::StatusCode::kOk:
      return 200;
    case absl::StatusCode::kInvalidArgument:
    case absl::StatusCode::kOutOfRange:
      return 400;
    case absl::StatusCode::kUnauthenticated:
      return 401;
    case absl::StatusCode::kPermissionDenied:
      return 403;
    case absl::StatusCode::kNotFound:
      return 404;
    case absl::StatusCode::kAlreadyExists:
    case absl::StatusCode::kAborted:
    case absl::StatusCode::kFailedPrecondition:
      return 409;
    case absl::StatusCode::kResourceExhausted:
      return 429;
    case absl::StatusCode::kCancelled:
      return 499;
    case absl::StatusCode::kUnimplemented:
      return 501;
    case absl::StatusCode::kUnavailable:
      return 503;
    case absl::StatusCode::kDeadlineExceeded:
      return 504;
    default:
      return 500;
  }
}

// {"error": {"code": "NOT_FOUND", "message": "..."}} with the matching HTTP status.
void SendError(httplib::Response& res, const absl::Status& s) {
  res.status = HttpStatusOf(s.code());
  std::string code = absl::StatusCodeToString(s.code());  // "NOT_FOUND"
  res.set_content(
      json({{"error", {{"code", code}, {"message", std::string(s.message())}}}}).dump() + "\n",
      "application/json");
  if (s.code() == absl::StatusCode::kUnauthenticated) {
    res.set_header("WWW-Authenticate", "Bearer");
  }
}

void SendJson(httplib::Response& res, const json& j, int status = 200) {
  res.status = status;
  res.set_content(j.dump(2) + "\n", "application/json");
}

// The host part of a Host or Origin value ("h:p", "[::1]:p", "scheme://h:p").
std::string_view HostOf(std::string_view v) {
  if (size_t p = v.find("://"); p != std::string_view::npos) v.remove_prefix(p + 3);
  if (!v.empty() && v.front() == '[') {
    const size_t end = v.find(']');
    return end == std::string_view::npos ? v : v.substr(0, end + 1);
  }
  return v.substr(0, v.find(':'));
}

bool IsLoopbackHostName(std::string_view host) {
  const std::string h = absl::AsciiStrToLower(std::string(host));
  return h == "localhost" || h == "[::1]" || absl::StartsWith(h, "127.");
}

// The Origin header, when present, must be this server's own (the page's): its host:port is
// the request's Host.
absl::Status CheckBrowserOrigin(const httplib::Request& req, bool loopback) {
  const std::string host = req.get_header_value("Host");
  if (loopback && !host.empty() && !IsLoopbackHostName(HostOf(host))) {
    return absl::PermissionDeniedError(
        absl::StrCat("Host \"", EscapeForLog(host, 80),
                     "\" is not a loopback name: this server listens on loopback only"));
  }
  if (req.has_header("Origin")) {
    const std::string value = req.get_header_value("Origin");
    std::string_view origin = value;
    if (size_t p = origin.find("://"); p != std::string_view::npos) origin.remove_prefix(p + 3);
    if (origin != host) {
      return absl::PermissionDeniedError(
          absl::StrCat("cross-site request refused: Origin \"", EscapeForLog(value, 80),
                       "\" is not this server (", EscapeForLog(host, 80), ")"));
    }
  }
  return absl::OkStatus();
}

// POST bodies: an image (image/..., application/octet-stream) or JSON (application/json).
absl::Status CheckContentType(const httplib::Request& req, bool image) {
  std::string type = req.get_header_value("Content-Type");
  type = absl::AsciiStrToLower(type.substr(0, type.find(';')));
  absl::StripAsciiWhitespace(&type);
  const bool ok = image ? (absl::StartsWith(type, "image/") || type == "application/octet-stream")
                        : type == "application/json";
  if (!ok) {
    return absl::InvalidArgumentError(
        absl::StrCat("Content-Type is \"", EscapeForLog(type, 80), "\"; ", req.path, " takes ",
                     image ? "an image (image/jpeg, image/png or application/octet-stream)"
                           : "application/json"));
  }
  return absl::OkStatus();
}

absl::StatusOr<std::string> BearerOf(const httplib::Request& req) {
  if (!req.has_header("Authorization")) return std::string();
  const std::string value = req.get_header_value("Authorization");
  const std::optional<std::string_view> token = BearerToken(value);
  if (!token) {
    return absl::UnauthenticatedError("the Authorization header is not \"Bearer TOKEN\"");
  }
  // It becomes gRPC metadata, where a byte outside printable ASCII is a fatal API misuse.
  for (const char ch : *token) {
    if (ch < 0x21 || ch > 0x7e) {
      return absl::UnauthenticatedError(
          "the bearer token holds a byte outside printable ASCII (tokens are base64url)");
    }
  }
  return std::string(*token);
}

// The common name of the client certificate the TLS handshake verified (--tls-client-ca), when
// it is a name the tokens file can hold ([A-Za-z0-9._@-], 1..64): it is the caller's identity,
// as over gRPC (auth.h, kHttpCertificateMetadata).
std::optional<std::string> VerifiedClientName(const httplib::Request& req) {
  if (req.ssl == nullptr) return std::nullopt;
  SSL* ssl = const_cast<SSL*>(req.ssl);  // OpenSSL's getters take a non-const SSL
  if (SSL_get_verify_result(ssl) != X509_V_OK) return std::nullopt;
  X509* peer = SSL_get1_peer_certificate(ssl);
  if (peer == nullptr) return std::nullopt;
  char name[128] = {};
  const int n =
      X509_NAME_get_text_by_NID(X509_get_subject_name(peer), NID_commonName, name, sizeof(name));
  X509_free(peer);
  if (n <= 0 || !CheckIdentityName(std::string_view(name, static_cast<size_t>(n))).ok()) {
    return std::nullopt;
  }
  return std::string(name, static_cast<size_t>(n));
}

// Query parameters.
absl::StatusOr<std::optional<int64_t>> IntParam(const httplib::Request& req, const char* name) {
  if (!req.has_param(name)) return std::optional<int64_t>();
  int64_t v = 0;
  const std::string s = req.get_param_value(name);
  if (!absl::SimpleAtoi(s, &v)) {
    return absl::InvalidArgumentError(
        absl::StrCat("query parameter ", name, "=\"", EscapeForLog(s, 40), "\" is not an integer"));
  }
  return std::optional<int64_t>(v);
}

absl::StatusOr<std::optional<double>> DoubleParam(const httplib::Request& req, const char* name) {
  if (!req.has_param(name)) return std::optional<double>();
  double v = 0;
  const std::string s = req.get_param_value(name);
  if (!absl::SimpleAtod(s, &v)) {
    return absl::InvalidArgumentError(
        absl::StrCat("query parameter ", name, "=\"", EscapeForLog(s, 40), "\" is not a number"));
  }
  return std::optional<double>(v);
}

absl::StatusOr<bool> BoolParam(const httplib::Request& req, const char* name, bool fallback) {
  if (!req.has_param(name)) return fallback;
  const std::string s = req.get_param_value(name);
  if (s == "1" || s == "true") return true;
  if (s == "0" || s == "false") return false;
  return absl::InvalidArgumentError(absl::StrCat("query parameter ", name, "=\"",
                                                 EscapeForLog(s, 40), "\" is not 0/1/true/false"));
}

absl::StatusOr<uint64_t> ViewIdOf(const std::string& text) {
  uint64_t id = 0;
  if (!absl::SimpleAtoi(text, &id)) {
    return absl::InvalidArgumentError(
        absl::StrCat("view id \"", EscapeForLog(text, 40), "\" is not a number"));
  }
  return id;
}

// A choice option given by name, as its command-line flag takes it ("extractor": "ours" for
// --extractor ours): its number; INVALID_ARGUMENT naming the choices; NOT_FOUND when `key` is
// not a choice option (model_options.h, OptionSpec::choices).
absl::StatusOr<int> ChoiceNamed(const std::string& key, const std::string& name) {
  std::vector<std::string_view> names;
  const core::ModelOptions defaults;
  core::ForEachModelOption(defaults, [&](const core::OptionSpec& spec, const auto&) {
    if (spec.name == key) names = core::OptionChoices(spec);
  });
  if (names.empty()) return absl::NotFoundError(key);
  std::string listed;
  for (size_t i = 0; i < names.size(); ++i) {
    if (names[i] == name) return static_cast<int>(i);
    listed += std::string(names[i]) + ", ";
  }
  return absl::InvalidArgumentError(absl::StrCat(key, " is \"", EscapeForLog(name, 40), "\", not ",
                                                 listed, "0 or ", names.size() - 1));
}

// The body of POST /v1/retrain: {"branching": 10, ...} (client::RetrainOptions' fields).
absl::StatusOr<client::RetrainOptions> RetrainOptionsOf(const std::string& body) {
  client::RetrainOptions o;
  if (absl::StripAsciiWhitespace(body).empty()) return o;
  const json j = json::parse(body, nullptr, /*allow_exceptions=*/false);
  if (j.is_discarded() || !j.is_object()) {
    return absl::InvalidArgumentError("the retrain body is not a JSON object");
  }
  for (const auto& item : j.items()) {
    const std::string& key = item.key();
    const json& v = item.value();
    const auto integer = [&](std::optional<int>* out) -> absl::Status {
      if (v.is_string()) {
        if (absl::StatusOr<int> c = ChoiceNamed(key, v.get<std::string>());
            c.status().code() != absl::StatusCode::kNotFound) {
          if (c.ok()) *out = *c;
          return c.status();
        }
      }
      if (!v.is_number_integer() || v.get<int64_t>() < INT32_MIN || v.get<int64_t>() > INT32_MAX) {
        return absl::InvalidArgumentError(absl::StrCat(key, " is ", v.dump(), ", not an integer"));
      }
      *out = v.get<int>();
      return absl::OkStatus();
    };
    const auto number = [&](std::optional<double>* out) -> absl::Status {
      if (!v.is_number()) {
        return absl::InvalidArgumentError(absl::StrCat(key, " is ", v.dump(), ", not a number"));
      }
      *out = v.get<double>();
      return absl::OkStatus();
    };
    const auto boolean = [&](std::optional<bool>* out) -> absl::Status {
      if (!v.is_boolean()) {
        return absl::InvalidArgumentError(absl::StrCat(key, " is ", v.dump(), ", not true/false"));
      }
      *out = v.get<bool>();
      return absl::OkStatus();
    };
    absl::Status s;
    if (key == "branching") {
      s = integer(&o.branching);
    } else if (key == "levels") {
      s = integer(&o.levels);
    } else if (key == "seed") {
      if (!v.is_number_unsigned()) {
        s = absl::InvalidArgumentError(
            absl::StrCat("seed is ", v.dump(), ", not an unsigned integer"));
      } else {
        o.seed = v.get<uint64_t>();
      }
    } else if (key == "max_iterations") {
      s = integer(&o.max_iterations);
    } else if (key == "max_image_side") {
      s = integer(&o.max_image_side);
    } else if (key == "min_image_side") {
      s = integer(&o.min_image_side);
    } else if (key == "upsample_first_octave") {
      s = boolean(&o.upsample_first_octave);
    } else if (key == "contrast_threshold") {
      s = number(&o.contrast_threshold);
    } else if (key == "edge_threshold") {
      s = number(&o.edge_threshold);
    } else if (key == "max_keypoints") {
      s = integer(&o.max_keypoints);
    } else if (key == "root_sift") {
      s = boolean(&o.root_sift);
    } else if (key == "extractor") {
      s = integer(&o.extractor);
    } else if (key == "stop_word_fraction") {
      s = number(&o.stop_word_fraction);
    } else if (key == "idf_refresh_fraction") {
      s = number(&o.idf_refresh_fraction);
    } else if (key == "max_training_descriptors") {
      s = integer(&o.max_training_descriptors);
    } else {
      s = absl::InvalidArgumentError(
          absl::StrCat("unknown retrain option \"", EscapeForLog(key, 40),
                       "\" (branching, levels, seed, max_iterations, max_image_side, "
                       "min_image_side, upsample_first_octave, contrast_threshold, "
                       "edge_threshold, max_keypoints, root_sift, extractor, stop_word_fraction, "
                       "idf_refresh_fraction, max_training_descriptors)"));
    }
    if (!s.ok()) return s;
  }
  return o;
}

}  // namespace

// The HTTP listener's certificate, key and client CA, handed to each TLS handshake by OpenSSL's
// certificate callback and re-read when a file changes: a new set replaces the one in use only
// once every file parses and the key matches the certificate (a half-written rotation keeps the
// old set), as gRPC's file watcher does for the gRPC listener.
class HttpApi::TlsFiles {
 public:
  TlsFiles(const HttpOptions& o)
      : cert_(o.tls_cert),
        key_(o.tls_key),
        ca_(o.tls_client_ca),
        reload_ns_(int64_t{o.tls_reload_seconds} * 1'000'000'000) {}

  // The first read; the error names the file.
  absl::Status Load() {
    absl::StatusOr<std::shared_ptr<const Set>> set = Read();
    if (!set.ok()) return set.status();
    core::MutexLock lock(&mu_);
    current_ = *std::move(set);
    stamps_ = Stamps();
    checked_ns_ = NowNs();
    return absl::OkStatus();
  }

  // SSL_CTX_set_cert_cb: the current set on this connection.
  static int OnHandshake(SSL* ssl, void* self) {
    const std::shared_ptr<const Set> set = static_cast<TlsFiles*>(self)->Current();
    if (SSL_use_cert_and_key(ssl, set->leaf, set->key, set->chain, 1) != 1) return 0;
    if (set->ca != nullptr && SSL_set1_verify_cert_store(ssl, set->ca) != 1) return 0;
    return 1;
  }

 private:
  struct Set {
    X509* leaf = nullptr;
    STACK_OF(X509) * chain = nullptr;
    EVP_PKEY* key = nullptr;
    X509_STORE* ca = nullptr;  // null without a client CA
    Set() = default;
    Set(const Set&) = delete;
    Set& operator=(const Set&) = delete;
    ~Set() {
      X509_free(leaf);
      sk_X509_pop_free(chain, X509_free);
      EVP_PKEY_free(key);
      X509_STORE_free(ca);
    }
  };
  static int64_t NowNs() {
    return std::chrono::duration_cast<std::chrono::nanoseconds>(
               std::chrono::steady_clock::now().time_since_epoch())
        .count();
  }
  // A missing file (or no client CA) stamps as FileStamp{}: a file that appears is a change.
  static FileStamp StampOf(const std::string& path) {
    return path.empty() ? FileStamp{} : FileStampOf(path, "TLS file").value_or(FileStamp{});
  }
  std::array<FileStamp, 3> Stamps() const { return {StampOf(cert_), StampOf(key_), StampOf(ca_)}; }

  absl::StatusOr<std::shared_ptr<const Set>> Read() const {
    auto set = std::make_shared<Set>();
    const auto fail = [](const std::string& what, const std::string& path) {
      ERR_clear_error();
      return absl::InvalidArgumentError(
          absl::StrCat("--http-listen: cannot read the TLS ", what, " ", path));
    };
    BIO* in = BIO_new_file(cert_.c_str(), "r");
    if (in == nullptr) return fail("certificate", cert_);
    set->leaf = PEM_read_bio_X509(in, nullptr, nullptr, nullptr);
    set->chain = sk_X509_new_null();
    while (set->leaf != nullptr && set->chain != nullptr) {
      X509* next = PEM_read_bio_X509(in, nullptr, nullptr, nullptr);
      if (next == nullptr) break;
      sk_X509_push(set->chain, next);
    }
    BIO_free(in);
    ERR_clear_error();  // the end of the chain reads as an error
    if (set->leaf == nullptr || set->chain == nullptr) return fail("certificate", cert_);
    in = BIO_new_file(key_.c_str(), "r");
    if (in == nullptr) return fail("key", key_);
    set->key = PEM_read_bio_PrivateKey(in, nullptr, nullptr, nullptr);
    BIO_free(in);
    if (set->key == nullptr) return fail("key", key_);
    if (X509_check_private_key(set->leaf, set->key) != 1) {
      ERR_clear_error();
      return absl::InvalidArgumentError(
          absl::StrCat("--http-listen: the TLS key ", key_, " does not match ", cert_));
    }
    if (!ca_.empty()) {
      set->ca = X509_STORE_new();
      if (set->ca == nullptr || X509_STORE_load_file(set->ca, ca_.c_str()) != 1) {
        return fail("client CA", ca_);
      }
    }
    return std::shared_ptr<const Set>(std::move(set));
  }

  std::shared_ptr<const Set> Current() {
    core::MutexLock lock(&mu_);
    const int64_t now = NowNs();
    if (now - checked_ns_ >= reload_ns_) {
      checked_ns_ = now;
      const std::array<FileStamp, 3> stamps = Stamps();
      if (stamps != stamps_) {
        absl::StatusOr<std::shared_ptr<const Set>> set = Read();
        if (set.ok()) {  // else the set in use stays, and the files are tried again next time
          current_ = *std::move(set);
          stamps_ = stamps;
        }
      }
    }
    return current_;
  }

  const std::string cert_, key_, ca_;
  const int64_t reload_ns_;
  core::Mutex mu_;
  std::shared_ptr<const Set> current_ ABSL_GUARDED_BY(mu_);
  std::array<FileStamp, 3> stamps_ ABSL_GUARDED_BY(mu_);
  int64_t checked_ns_ ABSL_GUARDED_BY(mu_) = 0;
};

HttpApi::HttpApi() = default;

absl::StatusOr<std::unique_ptr<HttpApi>> HttpApi::Start(
    const HttpOptions& options, const std::shared_ptr<grpc::Channel>& channel,
    const std::shared_ptr<spdlog::logger>& log) {
  const size_t colon = options.listen.rfind(':');
  int port = -1;
  if (colon == std::string::npos || !absl::SimpleAtoi(options.listen.substr(colon + 1), &port) ||
      port < 0 || port > 65535) {
    return absl::InvalidArgumentError(
        absl::StrCat("--http-listen ", options.listen, " is not HOST:PORT (port 0..65535)"));
  }
  std::string host = options.listen.substr(0, colon);
  if (host.size() >= 2 && host.front() == '[' && host.back() == ']') {
    host = host.substr(1, host.size() - 2);
  }
  std::unique_ptr<HttpApi> api(new HttpApi());
  if (options.tls_cert.empty()) {
    api->http_ = std::make_unique<httplib::Server>();
  } else {
    api->tls_files_ = std::make_unique<TlsFiles>(options);
    if (absl::Status s = api->tls_files_->Load(); !s.ok()) return s;
    TlsFiles* files = api->tls_files_.get();
    const bool client_ca = !options.tls_client_ca.empty();
    auto tls = std::make_unique<httplib::SSLServer>([files, client_ca](SSL_CTX& ctx) {
      SSL_CTX_set_min_proto_version(&ctx, TLS1_2_VERSION);
      SSL_CTX_set_options(&ctx, SSL_OP_NO_COMPRESSION | SSL_OP_NO_RENEGOTIATION);
      SSL_CTX_set_cert_cb(&ctx, &TlsFiles::OnHandshake, files);
      if (client_ca) {
        SSL_CTX_set_verify(&ctx, SSL_VERIFY_PEER | SSL_VERIFY_FAIL_IF_NO_PEER_CERT, nullptr);
      }
      return true;
    });
    if (!tls->is_valid()) {
      return absl::InternalError("--http-listen: OpenSSL could not make a TLS context");
    }
    api->http_ = std::move(tls);
    api->tls_ = true;
  }
  httplib::Server& http = *api->http_;
  const int threads = options.threads;
  http.new_task_queue = [threads] { return new httplib::ThreadPool(threads); };
  http.set_payload_max_length(options.max_body_bytes);
  http.set_read_timeout(10);
  http.set_write_timeout(10);
  http.set_keep_alive_timeout(30);
  const bool loopback = core::IsLoopbackAddress(options.listen);
  const double deadline_s = options.deadline_s;

  // A client for one request: its bearer token, the in-process channel, no retries (the HTTP
  // caller decides about those).
  const std::string secret = options.in_process_secret;
  auto client_for =
      [channel, deadline_s,
       secret](const httplib::Request& req) -> absl::StatusOr<std::unique_ptr<client::Client>> {
    absl::StatusOr<std::string> token = BearerOf(req);
    if (!token.ok()) return token.status();
    client::ClientOptions o;
    o.address = "odufinder-server (in process)";
    o.token = *token;
    o.deadline_s = deadline_s;
    o.max_attempts = 1;
    std::vector<std::pair<std::string, std::string>> metadata;
    if (std::optional<std::string> cn = VerifiedClientName(req); cn && !secret.empty()) {
      metadata.emplace_back(kHttpCertificateMetadata, secret + " " + *cn);
    }
    return client::internal::ChannelAccess::Over(channel, o, std::move(metadata));
  };

  // Wraps a handler: the browser checks, then `body` with a client, errors as JSON.
  using Body =
      std::function<absl::Status(const httplib::Request&, httplib::Response&, client::Client&)>;
  auto serve = [client_for, loopback](const Body& body) {
    return [client_for, loopback, body](const httplib::Request& req, httplib::Response& res) {
      res.set_header("Cache-Control", "no-store");
      if (absl::Status s = CheckBrowserOrigin(req, loopback); !s.ok()) return SendError(res, s);
      absl::StatusOr<std::unique_ptr<client::Client>> c = client_for(req);
      if (!c.ok()) return SendError(res, c.status());
      if (absl::Status s = body(req, res, **c); !s.ok()) SendError(res, s);
    };
  };

  // The page.
  auto page = [loopback](const char* type, const char* text) {
    return [loopback, type, text](const httplib::Request& req, httplib::Response& res) {
      if (absl::Status s = CheckBrowserOrigin(req, loopback); !s.ok()) return SendError(res, s);
      res.set_header("Content-Security-Policy",
                     "default-src 'self'; img-src 'self' blob: data:; style-src 'self' "
                     "'unsafe-inline'; frame-ancestors 'none'");
      res.set_header("X-Content-Type-Options", "nosniff");
      res.set_content(text, type);
    };
  };
  http.Get("/", page("text/html; charset=utf-8", kIndexHtml));
  http.Get("/app.js", page("text/javascript; charset=utf-8", kAppJs));

  http.Get("/healthz", serve([](const httplib::Request&, httplib::Response& res,
                                client::Client& c) -> absl::Status {
             absl::StatusOr<bool> r = c.Health();
             if (!r.ok()) return r.status();
             SendJson(res, {{"serving", *r}}, *r ? 200 : 503);
             return absl::OkStatus();
           }));
  http.Get("/v1/stats", serve([](const httplib::Request&, httplib::Response& res,
                                 client::Client& c) -> absl::Status {
             absl::StatusOr<client::ServerStats> s = c.GetStats();
             if (!s.ok()) return s.status();
             SendJson(res, client::StatsJson(*s));
             return absl::OkStatus();
           }));
  http.Get("/v1/objects", serve([](const httplib::Request&, httplib::Response& res,
                                   client::Client& c) -> absl::Status {
             absl::StatusOr<std::vector<client::ObjectInfo>> r = c.ListObjects();
             if (!r.ok()) return r.status();
             json all = json::array();
             for (const client::ObjectInfo& o : *r) all.push_back(client::ObjectJson(o));
             SendJson(res, all);
             return absl::OkStatus();
           }));
  http.Get(R"(/v1/objects/(.+))", serve([](const httplib::Request& req, httplib::Response& res,
                                           client::Client& c) -> absl::Status {
             auto r = c.GetObject(req.matches[1]);
             if (!r.ok()) return r.status();
             json views = json::array();
             for (const client::ViewInfo& v : r->second) views.push_back(client::ViewJson(v));
             SendJson(res, {{"object", client::ObjectJson(r->first)}, {"views", views}});
             return absl::OkStatus();
           }));
  http.Delete(R"(/v1/objects/(.+))", serve([](const httplib::Request& req, httplib::Response& res,
                                              client::Client& c) -> absl::Status {
                absl::StatusOr<uint64_t> r = c.DeleteObject(req.matches[1]);
                if (!r.ok()) return r.status();
                SendJson(res, {{"views_deleted", *r}});
                return absl::OkStatus();
              }));
  http.Get(
      R"(/v1/views/([^/]+)/image)", serve([](const httplib::Request& req, httplib::Response& res,
                                             client::Client& c) -> absl::Status {
        absl::StatusOr<uint64_t> id = ViewIdOf(req.matches[1]);
        if (!id.ok()) return id.status();
        absl::StatusOr<std::optional<int64_t>> side = IntParam(req, "max_side");
        if (!side.ok()) return side.status();
        const int64_t max_side = side->value_or(0);
        if (max_side < 0 || max_side > 4096) {
          return absl::InvalidArgumentError(
              absl::StrCat("max_side is ", max_side, ", must be 0 (256) or in 16..4096"));
        }
        absl::StatusOr<client::ViewImage> img = c.GetViewImage(*id, static_cast<int>(max_side));
        if (!img.ok()) return img.status();
        res.set_header("X-Stored-Size", absl::StrCat(img->stored_width, "x", img->stored_height));
        res.set_content(std::move(img->jpeg), "image/jpeg");
        return absl::OkStatus();
      }));
  http.Delete(R"(/v1/views/([^/]+))", serve([](const httplib::Request& req, httplib::Response& res,
                                               client::Client& c) -> absl::Status {
                absl::StatusOr<uint64_t> id = ViewIdOf(req.matches[1]);
                if (!id.ok()) return id.status();
                absl::StatusOr<bool> r = c.DeleteView(*id);
                if (!r.ok()) return r.status();
                SendJson(res, {{"deleted", *id}, {"object_deleted", *r}});
                return absl::OkStatus();
              }));
  http.Post("/v1/views", serve([](const httplib::Request& req, httplib::Response& res,
                                  client::Client& c) -> absl::Status {
              if (absl::Status s = CheckContentType(req, true); !s.ok()) return s;
              if (!req.has_param("label")) {
                return absl::InvalidArgumentError("POST /v1/views needs ?label=LABEL");
              }
              client::AddViewOptions o;
              o.request_id = req.get_param_value("request_id");
              o.source = req.has_param("source") ? req.get_param_value("source") : "http";
              o.robot_id = req.get_param_value("robot_id");
              absl::StatusOr<client::AddViewResult> r =
                  c.AddView(req.get_param_value("label"), req.body, o);
              if (!r.ok()) return r.status();
              SendJson(res, client::AddViewJson(req.get_param_value("name"), *r),
                       r->duplicate ? 200 : 201);
              return absl::OkStatus();
            }));
  http.Post("/v1/recognize", serve([](const httplib::Request& req, httplib::Response& res,
                                      client::Client& c) -> absl::Status {
              if (absl::Status s = CheckContentType(req, true); !s.ok()) return s;
              client::RecognizeOptions o;
              absl::StatusOr<std::optional<int64_t>> top_n = IntParam(req, "top_n");
              if (!top_n.ok()) return top_n.status();
              if (*top_n) {
                if (**top_n < 1 || **top_n > 100) {
                  return absl::InvalidArgumentError(
                      absl::StrCat("top_n is ", **top_n, ", must be in 1..100"));
                }
                o.top_n = static_cast<int>(**top_n);
              }
              absl::StatusOr<std::optional<double>> min_conf = DoubleParam(req, "min_confidence");
              if (!min_conf.ok()) return min_conf.status();
              o.min_confidence = *min_conf;
              for (auto [flag, out, fallback] :
                   {std::tuple<const char*, bool*, bool>{"clusters", &o.clusters, true},
                    {"verify", &o.verify, true},
                    {"evidence", &o.evidence, false}}) {
                absl::StatusOr<bool> b = BoolParam(req, flag, fallback);
                if (!b.ok()) return b.status();
                *out = *b;
              }
              if (req.has_param("scope")) {
                o.scope = absl::StrSplit(req.get_param_value("scope"), ',', absl::SkipEmpty());
              }
              o.robot_id = req.get_param_value("robot_id");
              absl::StatusOr<client::Recognition> r = c.Recognize(req.body, o);
              if (!r.ok()) return r.status();
              SendJson(res, client::RecognitionJson(req.get_param_value("name"), *r));
              return absl::OkStatus();
            }));
  http.Get("/v1/retrain", serve([](const httplib::Request&, httplib::Response& res,
                                   client::Client& c) -> absl::Status {
             absl::StatusOr<client::ServerStats> s = c.GetStats();
             if (!s.ok()) return s.status();
             SendJson(res, {{"running", s->retrain_running},
                            {"progress", client::ProgressJson(s->retrain_progress)},
                            {"model_version", s->model_version}});
             return absl::OkStatus();
           }));
  http.Post("/v1/retrain", serve([](const httplib::Request& req, httplib::Response& res,
                                    client::Client& c) -> absl::Status {
              if (absl::Status s = CheckContentType(req, false); !s.ok()) return s;
              absl::StatusOr<client::RetrainOptions> o = RetrainOptionsOf(req.body);
              if (!o.ok()) return o.status();
              absl::StatusOr<client::RetrainProgress> p = c.StartRetrain(*o);
              if (!p.ok()) return p.status();
              SendJson(res, {{"started", true}, {"progress", client::ProgressJson(*p)}}, 202);
              return absl::OkStatus();
            }));
  http.Post("/v1/retrain/cancel", serve([](const httplib::Request& req, httplib::Response& res,
                                           client::Client& c) -> absl::Status {
              if (absl::Status s = CheckContentType(req, false); !s.ok()) return s;
              absl::StatusOr<bool> r = c.CancelRetrain();
              if (!r.ok()) return r.status();
              SendJson(res, {{"cancelled", *r}});
              return absl::OkStatus();
            }));
  http.set_error_handler([](const httplib::Request& req, httplib::Response& res) {
    if (!res.body.empty()) return;  // a handler's own error
    if (res.status == 404) {
      SendError(res, absl::NotFoundError(absl::StrCat(req.method, " ", EscapeForLog(req.path, 80),
                                                      ": no such endpoint (docs/HTTP.md)")));
    } else if (res.status == 413) {
      SendError(res, absl::InvalidArgumentError("the request body is larger than the server "
                                                "accepts (--max-message-bytes)"));
      res.status = 413;
    }
  });
  http.set_exception_handler(
      [](const httplib::Request&, httplib::Response& res, const std::exception_ptr& ep) {
        std::string what = "an unknown exception";
        try {
          std::rethrow_exception(ep);
        } catch (const std::exception& e) {
          what = e.what();
        } catch (...) {
        }
        SendError(res, absl::InternalError("the HTTP handler failed: " + what));
      });
  const bool json_logs = options.json_logs;
  http.set_logger([log, json_logs](const httplib::Request& req, const httplib::Response& res) {
    if (log) {
      log->info("{}", MessageBody(json_logs, absl::StrCat("http ", req.method, " ",
                                                          EscapeForLog(req.path, 120), " ",
                                                          res.status, " from ", req.remote_addr)));
    }
  });

  if (port == 0) {
    api->port_ = http.bind_to_any_port(host);
  } else {
    api->port_ = http.bind_to_port(host, port) ? port : -1;
  }
  if (api->port_ <= 0) {
    return absl::UnavailableError("cannot listen on --http-listen " + options.listen);
  }
  api->thread_ = std::thread([&http] { http.listen_after_bind(); });
  return api;
}

void HttpApi::Stop() {
  if (!thread_.joinable()) return;
  http_->stop();
  thread_.join();
}

HttpApi::~HttpApi() { Stop(); }

}  // namespace odu::server
