// Trust against a real odufinder-server (issue 12, docs/SECURITY.md): TLS and mTLS with
// certificates made here by scripts/make-certs.sh, bearer tokens and roles (every RPC x {no
// token, wrong token, reader, robot, admin}), the client's refusals, token and certificate
// reload, backups confined to --backup-dir, and the audit trail.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <signal.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <functional>
#include <iterator>
#include <map>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "odu/client/client.h"
#include "server_harness.h"
#include "test_support.h"

namespace odu::testing {
namespace {

namespace v1 = odufinder::v1;
namespace fs = std::filesystem;

std::string ReadText(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream s;
  s << in.rdbuf();
  return s.str();
}

void WriteText(const std::string& path, const std::string& text) {
  // Through a rename, as an editor or a mounted secret changes a file.
  std::ofstream(path + ".new", std::ios::binary) << text;
  fs::rename(path + ".new", path);
}

std::string Jpeg(const cv::Mat& img) {
  std::vector<uint8_t> buf;
  cv::imencode(".jpg", img, buf, {cv::IMWRITE_JPEG_QUALITY, 90});
  return {buf.begin(), buf.end()};
}

// Certificates, tokens and files shared by the tests of this binary.
struct Site {
  std::string dir;
  std::map<std::string, std::string> token;  // role -> token
  std::string tokens_file;
  std::string Pem(const std::string& name) const { return ReadText(dir + "/" + name); }
};

Site* site = nullptr;

std::string Sh(const std::string& cmd) {
  int code = -1;
  std::string out = RunCommand(cmd + " 2>&1", &code);
  EXPECT_EQ(code, 0) << cmd << "\n" << out;
  return out;
}

class SecurityEnvironment : public ::testing::Environment {
 public:
  void SetUp() override {
    site = new Site;
    site->dir = ::testing::TempDir() + "/odu_security_" + std::to_string(getpid());
    fs::remove_all(site->dir);
    Sh("bash " ODU_SOURCE_DIR "/scripts/make-certs.sh " + site->dir +
       " --client cam-1 --client stranger --expired-client old");
    // Another CA's client certificate: not signed by the site CA.
    Sh("bash " ODU_SOURCE_DIR "/scripts/make-certs.sh " + site->dir + "/other --client cam-1");
    std::string lines = "# made by security_test\n";
    for (const char* role : {"reader", "robot", "admin"}) {
      const std::string out =
          Sh(ODU_CLI_BIN " token new --name " + std::string(role) + "-1 --role " + role);
      const size_t nl = out.find('\n');
      ASSERT_NE(nl, std::string::npos) << out;
      site->token[role] = out.substr(0, nl);
      lines += out.substr(nl + 1);
    }
    lines += "cam-1\trobot\tx509\nold\tadmin\tx509\n";
    site->tokens_file = site->dir + "/tokens.tsv";
    WriteText(site->tokens_file, lines);
  }
  void TearDown() override {
    fs::remove_all(site->dir);
    delete site;
  }
};
const auto* const kEnv = ::testing::AddGlobalTestEnvironment(new SecurityEnvironment);

std::shared_ptr<grpc::ChannelCredentials> Tls(const std::string& client = "",
                                              const std::string& ca = "ca.pem") {
  grpc::SslCredentialsOptions o;
  o.pem_root_certs = site->Pem(ca);
  if (!client.empty()) {
    o.pem_cert_chain = site->Pem(client + ".pem");
    o.pem_private_key = site->Pem(client + ".key");
  }
  return grpc::SslCredentials(o);
}

std::vector<std::string> TlsArgs(bool mtls) {
  std::vector<std::string> a = {"--tls-cert",    site->dir + "/server.pem",
                                "--tls-key",     site->dir + "/server.key",
                                "--auth-tokens", site->tokens_file};
  if (mtls) {
    a.push_back("--tls-client-ca");
    a.push_back(site->dir + "/ca.pem");
  }
  return a;
}

std::shared_ptr<grpc::Channel> ChannelTo(const ServerProcess& server,
                                         std::shared_ptr<grpc::ChannelCredentials> creds) {
  grpc::ChannelArguments args;
  args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
  return grpc::CreateCustomChannel("127.0.0.1:" + std::to_string(server.port()), creds, args);
}

// One call of each RPC with `token` ("" = none); the status code.
using Call = std::function<grpc::StatusCode(v1::Odufinder::Stub&, const std::string& token)>;

std::unique_ptr<grpc::ClientContext> Ctx(const std::string& token) {
  auto ctx = ContextWithTimeout(std::chrono::seconds(20));
  if (!token.empty()) ctx->AddMetadata("authorization", "Bearer " + token);
  return ctx;
}

std::vector<std::pair<std::string, Call>> EveryRpc() {
  static const std::string jpeg = Jpeg(LoadSample("box.png"));
  static std::atomic<int> backups{0};
  std::vector<std::pair<std::string, Call>> calls;
  calls.emplace_back("Recognize", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::RecognizeRequest req;
    req.set_image(jpeg);
    v1::RecognizeResponse resp;
    return s.Recognize(Ctx(t).get(), req, &resp).error_code();
  });
  calls.emplace_back("ListObjects", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::ListObjectsResponse resp;
    return s.ListObjects(Ctx(t).get(), {}, &resp).error_code();
  });
  calls.emplace_back("GetObject", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::GetObjectRequest req;
    req.set_label("box");
    v1::GetObjectResponse resp;
    return s.GetObject(Ctx(t).get(), req, &resp).error_code();
  });
  calls.emplace_back("GetStats", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::GetStatsResponse resp;
    return s.GetStats(Ctx(t).get(), {}, &resp).error_code();
  });
  calls.emplace_back("AddView", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::AddViewRequest req;
    req.set_label("box");
    req.set_image(jpeg);
    req.set_request_id("matrix-" + t.substr(0, 12));
    v1::AddViewResponse resp;
    return s.AddView(Ctx(t).get(), req, &resp).error_code();
  });
  calls.emplace_back("Retrain", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::RetrainRequest req;
    req.set_branching(1);  // refused after the role check: no retrain runs
    auto ctx = Ctx(t);
    std::unique_ptr<grpc::ClientReader<v1::RetrainProgress>> r = s.Retrain(ctx.get(), req);
    v1::RetrainProgress msg;
    while (r->Read(&msg)) {
    }
    return r->Finish().error_code();
  });
  calls.emplace_back("CancelRetrain", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::CancelRetrainResponse resp;
    return s.CancelRetrain(Ctx(t).get(), {}, &resp).error_code();
  });
  calls.emplace_back("DeleteView", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::DeleteViewRequest req;
    req.set_view_id(987654);
    v1::DeleteViewResponse resp;
    return s.DeleteView(Ctx(t).get(), req, &resp).error_code();
  });
  calls.emplace_back("DeleteObject", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::DeleteObjectRequest req;
    req.set_label("no-such-object");
    v1::DeleteObjectResponse resp;
    return s.DeleteObject(Ctx(t).get(), req, &resp).error_code();
  });
  calls.emplace_back("Backup", [](v1::Odufinder::Stub& s, const std::string& t) {
    v1::BackupRequest req;
    req.set_name("matrix-" + std::to_string(++backups) + ".db");
    v1::BackupResponse resp;
    return s.Backup(Ctx(t).get(), req, &resp).error_code();
  });
  return calls;
}

int RoleRank(const std::string& role) { return role == "reader" ? 0 : role == "robot" ? 1 : 2; }
int Needs(const std::string& method) {
  if (method == "AddView") return 1;
  for (const char* m : {"Retrain", "CancelRetrain", "DeleteView", "DeleteObject", "Backup"}) {
    if (method == m) return 2;
  }
  return 0;
}

// Every RPC x {no token, wrong token, reader, robot, admin}: UNAUTHENTICATED, PERMISSION_DENIED
// or the method's own answer (never one of those two).
void CheckMatrix(v1::Odufinder::Stub& stub, bool certificate_stands_for_robot) {
  for (const auto& [method, call] : EveryRpc()) {
    SCOPED_TRACE(method);
    const grpc::StatusCode none = call(stub, "");
    if (certificate_stands_for_robot) {
      // The client certificate (CN cam-1, an x509 line with role robot) is the identity.
      EXPECT_EQ(none, Needs(method) <= 1 ? none : grpc::PERMISSION_DENIED);
      EXPECT_NE(none, grpc::UNAUTHENTICATED);
      if (Needs(method) <= 1) {
        EXPECT_NE(none, grpc::PERMISSION_DENIED);
      }
    } else {
      EXPECT_EQ(none, grpc::UNAUTHENTICATED);
    }
    EXPECT_EQ(call(stub, "odu_not-a-token-of-this-site"), grpc::UNAUTHENTICATED)
        << "a wrong token is refused even when a certificate would do";
    for (const char* role : {"reader", "robot", "admin"}) {
      const grpc::StatusCode c = call(stub, site->token.at(role));
      if (RoleRank(role) >= Needs(method)) {
        EXPECT_NE(c, grpc::UNAUTHENTICATED) << role;
        EXPECT_NE(c, grpc::PERMISSION_DENIED) << role;
      } else {
        EXPECT_EQ(c, grpc::PERMISSION_DENIED) << role;
      }
    }
  }
}

ServerOptions SecureServer(bool mtls, std::vector<std::string> more = {}) {
  ServerOptions o;
  o.extra_args = TlsArgs(mtls);
  o.extra_args.insert(o.extra_args.end(), more.begin(), more.end());
  o.credentials = Tls(mtls ? "client-cam-1" : "");
  return o;
}

TEST(Security, RoleMatrixOverTls) {
  const std::string backups = site->dir + "/backups-tls";
  fs::create_directories(backups);
  ServerProcess server(SecureServer(false, {"--backup-dir", backups}));
  ASSERT_TRUE(server.Start());
  CheckMatrix(server.stub(), false);
  // Health needs no token (probes carry none).
  grpc::health::v1::HealthCheckResponse h;
  ASSERT_TRUE(
      server.health().Check(ContextWithTimeout(std::chrono::seconds(5)).get(), {}, &h).ok());
  EXPECT_EQ(h.status(), grpc::health::v1::HealthCheckResponse::SERVING);
  // A known token without the role: the message names the method and the role it needs.
  v1::DeleteObjectRequest req;
  req.set_label("x");
  v1::DeleteObjectResponse resp;
  const grpc::Status s = server.stub().DeleteObject(Ctx(site->token["robot"]).get(), req, &resp);
  EXPECT_EQ(s.error_code(), grpc::PERMISSION_DENIED);
  EXPECT_EQ(s.error_message(), "DeleteObject needs role admin; robot-1 has role robot");
  // GetStats counts the calls of each identity.
  v1::GetStatsResponse stats;
  ASSERT_TRUE(server.stub().GetStats(Ctx(site->token["admin"]).get(), {}, &stats).ok());
  EXPECT_GE(stats.calls_by_identity().at("reader-1"), 10u);
  EXPECT_GE(stats.calls_by_identity().at("admin-1"), 11u);
  EXPECT_EQ(stats.calls_by_identity().count("anonymous"), 0u);
}

TEST(Security, RoleMatrixOverMtlsWithTheCertificateAsIdentity) {
  const std::string backups = site->dir + "/backups-mtls";
  fs::create_directories(backups);
  ServerProcess server(SecureServer(true, {"--backup-dir", backups}));
  ASSERT_TRUE(server.Start());
  CheckMatrix(server.stub(), true);
}

TEST(Security, TheHttpGatewaysCertificateMetadataIsNotBelievedFromTheNetwork) {
  // With --http-listen the server vouches for the HTTP listener's verified client certificates
  // over its in-process channel (service.h, kHttpCertificateMetadata) with a secret made at
  // start-up; a network caller claiming to be the gateway is refused, whatever it guesses.
  ServerProcess server(SecureServer(true, {"--http-listen", "127.0.0.1:0"}));
  ASSERT_TRUE(server.Start());
  for (const std::string value : {"guess admin-1", "admin-1", " admin-1", ""}) {
    v1::GetStatsResponse resp;
    auto ctx = Ctx("");
    ctx->AddMetadata("odu-http-client-certificate", value);
    const grpc::Status s = server.stub().GetStats(ctx.get(), {}, &resp);
    EXPECT_EQ(s.error_code(), grpc::UNAUTHENTICATED) << "'" << value << "'";
    EXPECT_NE(s.error_message().find("odu-http-client-certificate"), std::string::npos)
        << s.error_message();
  }
  // The same call without it: cam-1's certificate is its identity (role robot).
  v1::GetStatsResponse resp;
  EXPECT_TRUE(server.stub().GetStats(Ctx("").get(), {}, &resp).ok());
}

TEST(Security, TlsRefusesPlaintextUntrustedAndExpiredClients) {
  ServerProcess server(SecureServer(true));
  ASSERT_TRUE(server.Start());
  auto stats_code = [&](std::shared_ptr<grpc::ChannelCredentials> creds) {
    auto stub = v1::Odufinder::NewStub(ChannelTo(server, creds));
    v1::GetStatsResponse resp;
    auto ctx = Ctx(site->token["reader"]);
    ctx->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(5));
    return stub->GetStats(ctx.get(), {}, &resp).error_code();
  };
  EXPECT_EQ(stats_code(grpc::InsecureChannelCredentials()), grpc::UNAVAILABLE) << "plaintext";
  EXPECT_EQ(stats_code(Tls("")), grpc::UNAVAILABLE) << "TLS without a client certificate";
  EXPECT_EQ(stats_code(Tls("other/client-cam-1")), grpc::UNAVAILABLE) << "another CA's";
  EXPECT_EQ(stats_code(Tls("client-old")), grpc::UNAVAILABLE) << "expired in 2020";
  EXPECT_EQ(stats_code(Tls("client-stranger")), grpc::OK) << "signed by the site CA, and a token";
  // The server must not be trusted blindly either: a client with another CA refuses it.
  EXPECT_EQ(stats_code(Tls("client-cam-1", "other/ca.pem")), grpc::UNAVAILABLE);
  // A certificate whose name is not in the tokens file, without a token: unauthenticated.
  auto stub = v1::Odufinder::NewStub(ChannelTo(server, Tls("client-stranger")));
  v1::GetStatsResponse resp;
  const grpc::Status s = stub->GetStats(Ctx("").get(), {}, &resp);
  EXPECT_EQ(s.error_code(), grpc::UNAUTHENTICATED);
  EXPECT_NE(s.error_message().find("\"stranger\""), std::string::npos) << s.error_message();
}

TEST(Security, TheClientLibrarySpeaksTlsAndSendsTokensOnlyWhereSafe) {
  ServerProcess server(SecureServer(true));
  ASSERT_TRUE(server.Start());
  client::ClientOptions o;
  o.address = "127.0.0.1:" + std::to_string(server.port());
  o.tls_root_certs_pem = site->Pem("ca.pem");
  o.tls_cert_chain_pem = site->Pem("client-cam-1.pem");
  o.tls_private_key_pem = site->Pem("client-cam-1.key");
  o.max_attempts = 1;
  absl::StatusOr<std::unique_ptr<client::Client>> c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok()) << c.status();
  ASSERT_TRUE((*c)->GetStats().ok()) << "cam-1's certificate is a robot";
  EXPECT_EQ((*c)->DeleteObject("x").status().code(), absl::StatusCode::kPermissionDenied);
  o.token = site->token["admin"];
  c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok());
  EXPECT_EQ((*c)->DeleteObject("x").status().code(), absl::StatusCode::kNotFound)
      << "the admin's token: past the role check";
  // A server name other than the address's host: the certificate has localhost.
  o.address = "localhost:" + std::to_string(server.port());
  o.tls_server_name = "localhost";
  c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok());
  EXPECT_TRUE((*c)->GetStats().ok());
  o.tls_server_name = "odufinder.elsewhere";
  c = client::Client::Connect(o);
  ASSERT_TRUE(c.ok());
  EXPECT_EQ((*c)->GetStats().status().code(), absl::StatusCode::kUnavailable)
      << "the certificate does not carry that name";

  // Plaintext: a token goes to loopback only.
  client::ClientOptions plain;
  plain.token = site->token["admin"];
  for (const char* address : {"10.1.2.3:50051", "odufinder.site:50051", "[2001:db8::1]:50051",
                              "0.0.0.0:50051", "127.example.com:50051"}) {
    plain.address = address;
    absl::StatusOr<std::unique_ptr<client::Client>> refused = client::Client::Connect(plain);
    EXPECT_EQ(refused.status().code(), absl::StatusCode::kInvalidArgument) << address;
    EXPECT_NE(refused.status().message().find("plaintext"), std::string::npos);
  }
  for (const char* address : {"127.0.0.1:50051", "localhost:50051", "[::1]:50051"}) {
    plain.address = address;
    EXPECT_TRUE(client::Client::Connect(plain).ok()) << address;
  }
  plain.address = "127.0.0.1:1";
  plain.token = "two words";
  EXPECT_EQ(client::Client::Connect(plain).status().code(), absl::StatusCode::kInvalidArgument);
}

TEST(Security, TokensAreReloadedOnChangeAndOnSighup) {
  const std::string tokens = site->dir + "/reload-tokens.tsv";
  WriteText(tokens, ReadText(site->tokens_file));
  ServerOptions o = SecureServer(false);
  o.extra_args[5] = tokens;
  ServerProcess server(o);
  ASSERT_TRUE(server.Start());
  auto code = [&](const std::string& token) {
    v1::GetStatsResponse resp;
    return server.stub().GetStats(Ctx(token).get(), {}, &resp).error_code();
  };
  ASSERT_EQ(code(site->token["reader"]), grpc::OK);
  // Revoke every token but the admin's: polled once a second.
  std::string text = ReadText(site->tokens_file);
  std::string kept;
  std::istringstream lines(text);
  for (std::string line; std::getline(lines, line);) {
    if (line.rfind("admin-1\t", 0) == 0) kept += line + "\n";
  }
  WriteText(tokens, kept);
  EXPECT_TRUE(WaitUntil([&] { return code(site->token["reader"]) == grpc::UNAUTHENTICATED; }, 10))
      << "a revoked token is refused within seconds";
  EXPECT_EQ(code(site->token["admin"]), grpc::OK);
  // A broken edit keeps the table in use, and says so in the log.
  WriteText(tokens, kept + "broken line\n");
  EXPECT_TRUE(
      WaitUntil([&] { return server.Log().find("not reloaded") != std::string::npos; }, 10));
  EXPECT_EQ(code(site->token["admin"]), grpc::OK);
  // SIGHUP re-reads at once, changed or not, and says so.
  WriteText(tokens, text);
  ASSERT_EQ(kill(server.pid(), SIGHUP), 0);
  EXPECT_TRUE(WaitUntil([&] { return code(site->token["reader"]) == grpc::OK; }, 5));
  EXPECT_NE(server.Log().find("SIGHUP"), std::string::npos);
}

TEST(Security, CertificatesAreReloadedWithoutDroppingConnections) {
  const std::string dir = site->dir + "/rotating";
  fs::create_directories(dir);
  fs::copy_file(site->dir + "/server.pem", dir + "/server.pem");
  fs::copy_file(site->dir + "/server.key", dir + "/server.key");
  ServerOptions o = SecureServer(false, {"--tls-reload-seconds", "1"});
  o.extra_args[1] = dir + "/server.pem";
  o.extra_args[3] = dir + "/server.key";
  ServerProcess server(o);
  ASSERT_TRUE(server.Start());
  std::shared_ptr<grpc::Channel> kept = ChannelTo(server, Tls(""));
  auto kept_stub = v1::Odufinder::NewStub(kept);
  v1::GetStatsResponse resp;
  ASSERT_TRUE(kept_stub->GetStats(Ctx(site->token["reader"]).get(), {}, &resp).ok());
  // A new site CA and server certificate, swapped in place of the old (as a rotation does).
  Sh("bash " ODU_SOURCE_DIR "/scripts/make-certs.sh " + dir + "/new");
  WriteText(dir + "/server.key", ReadText(dir + "/new/server.key"));
  WriteText(dir + "/server.pem", ReadText(dir + "/new/server.pem"));
  auto fresh_with = [&](const std::string& ca) {
    grpc::SslCredentialsOptions so;
    so.pem_root_certs = ReadText(ca);
    auto stub = v1::Odufinder::NewStub(ChannelTo(server, grpc::SslCredentials(so)));
    v1::GetStatsResponse r;
    auto ctx = Ctx(site->token["reader"]);
    ctx->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(3));
    return stub->GetStats(ctx.get(), {}, &r).error_code();
  };
  EXPECT_TRUE(WaitUntil([&] { return fresh_with(dir + "/new/ca.pem") == grpc::OK; }, 15))
      << "new connections get the new certificate";
  EXPECT_EQ(fresh_with(site->dir + "/ca.pem"), grpc::UNAVAILABLE) << "and no longer the old";
  EXPECT_TRUE(kept_stub->GetStats(Ctx(site->token["reader"]).get(), {}, &resp).ok())
      << "the connection made before the rotation is kept";
}

TEST(Security, BackupsStayInTheBackupFolder) {
  const std::string backups = site->dir + "/backups";
  const std::string outside = site->dir + "/outside";
  fs::create_directories(backups);
  fs::create_directories(outside);
  std::ofstream(outside + "/precious") << "not the server's";
  fs::create_symlink(outside + "/precious", backups + "/planted");
  std::ofstream(backups + "/taken") << "an operator's file";
  std::ofstream(backups + "/fresh.partial") << "not the server's either";
  ServerProcess server(SecureServer(false, {"--backup-dir", backups}));
  ASSERT_TRUE(server.Start());
  auto backup = [&](const std::string& name) {
    v1::BackupRequest req;
    req.set_name(name);
    v1::BackupResponse resp;
    return server.stub().Backup(Ctx(site->token["admin"]).get(), req, &resp);
  };
  for (const std::string& name :
       {std::string("../x"), std::string("/etc/passwd"), std::string("a/b"), std::string(".hidden"),
        std::string(""), std::string(".."), std::string("x..y"), std::string(65, 'a'),
        std::string("new\nline"), std::string("fresh.partial"), std::string(outside + "/y")}) {
    const grpc::Status s = backup(name);
    EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT) << name;
    EXPECT_EQ(s.error_message().find('\n'), std::string::npos) << "escaped: " << s.error_message();
  }
  EXPECT_EQ(backup("planted").error_code(), grpc::ALREADY_EXISTS) << "a symlink is a name taken";
  EXPECT_EQ(backup("taken").error_code(), grpc::ALREADY_EXISTS);
  const grpc::Status ok = backup("fresh");
  ASSERT_TRUE(ok.ok()) << ok.error_message();
  EXPECT_EQ(backup("fresh").error_code(), grpc::ALREADY_EXISTS) << "never replaced";
  EXPECT_EQ(ReadText(outside + "/precious"), "not the server's");
  EXPECT_EQ(ReadText(backups + "/taken"), "an operator's file");
  EXPECT_EQ(ReadText(backups + "/fresh.partial"), "not the server's either");
  struct stat st {};
  ASSERT_EQ(stat((backups + "/fresh").c_str(), &st), 0);
  EXPECT_EQ(st.st_mode & 0777, 0600u);
  std::vector<std::string> names;
  for (const auto& e : fs::directory_iterator(backups)) names.push_back(e.path().filename());
  std::sort(names.begin(), names.end());
  EXPECT_EQ(names, (std::vector<std::string>{"fresh", "fresh.partial", "planted", "taken"}))
      << "no temporary file left behind";
  EXPECT_EQ(std::distance(fs::directory_iterator(outside), fs::directory_iterator()), 1);
}

TEST(Security, WithoutABackupFolderBackupIsRefused) {
  ServerProcess server;
  ASSERT_TRUE(server.Start());
  v1::BackupRequest req;
  req.set_name("x");
  v1::BackupResponse resp;
  const grpc::Status s = server.stub().Backup(Ctx("").get(), req, &resp);
  EXPECT_EQ(s.error_code(), grpc::FAILED_PRECONDITION);
  EXPECT_NE(s.error_message().find("--backup-dir"), std::string::npos);
}

TEST(Security, EveryChangeIsAuditedWithWhoWhatAndTheResult) {
  const std::string audit = site->dir + "/audit.jsonl";
  ServerProcess server(SecureServer(false, {"--audit-log", audit}));
  ASSERT_TRUE(server.Start());
  for (const auto& [method, call] : EveryRpc()) call(server.stub(), site->token["robot"]);
  v1::DeleteObjectRequest del;
  del.set_label("box\n2026-01-01 00:00:00 info forged");
  v1::DeleteObjectResponse resp;
  server.stub().DeleteObject(Ctx(site->token["admin"]).get(), del, &resp);
  ASSERT_EQ(server.Stop(), 0);
  std::vector<nlohmann::json> lines;
  std::istringstream in(ReadText(audit));
  for (std::string line; std::getline(in, line);) lines.push_back(nlohmann::json::parse(line));
  // AddView, Retrain, CancelRetrain, DeleteView, DeleteObject, Backup by robot-1, and one
  // DeleteObject by admin-1; no line for the reading calls.
  ASSERT_EQ(lines.size(), 7u) << ReadText(audit);
  EXPECT_EQ(lines[0]["method"], "AddView");
  EXPECT_EQ(lines[0]["identity"], "robot-1");
  EXPECT_EQ(lines[0]["role"], "robot");
  EXPECT_EQ(lines[0]["target"], "box");
  EXPECT_EQ(lines[0]["status"], "OK");
  EXPECT_EQ(lines[1]["method"], "Retrain");
  EXPECT_EQ(lines[1]["status"], "PERMISSION_DENIED");
  EXPECT_EQ(lines[5]["method"], "Backup");
  for (const char* key : {"time", "peer", "via"}) EXPECT_TRUE(lines[6].contains(key)) << key;
  EXPECT_EQ(lines[6]["identity"], "admin-1");
  EXPECT_EQ(lines[6]["target"], "box\\x0A2026-01-01 00:00:00 info forged");
  EXPECT_EQ(server.Log().find("\n2026-01-01 00:00:00 info forged"), std::string::npos)
      << "no caller string starts a log line";
}

TEST(Security, CallerStringsAreCheckedBeforeAnyWorkAndNeverReachALogRaw) {
  ServerProcess server;
  ASSERT_TRUE(server.Start());
  const std::string jpeg = Jpeg(LoadSample("box.png"));
  auto add = [&](const std::string& label, const std::string& request_id,
                 const std::string& image) {
    v1::AddViewRequest req;
    req.set_label(label);
    req.set_request_id(request_id);
    req.set_image(image);
    v1::AddViewResponse resp;
    return server.stub().AddView(Ctx("").get(), req, &resp);
  };
  // Invalid UTF-8 in a label: the server's own INVALID_ARGUMENT (the field is bytes on the wire),
  // and a log line for it.
  grpc::Status s = add("box\xFF\xFE", "r1", jpeg);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT);
  EXPECT_NE(s.error_message().find("not valid UTF-8"), std::string::npos) << s.error_message();
  EXPECT_TRUE(WaitUntil([&] { return server.Log().find("\\xFF\\xFE") != std::string::npos; }, 5))
      << server.Log();
  // A 100 KB label: refused with a short message (it fits the client's 8 KB metadata limit).
  s = add(std::string(100000, 'L'), "r2", jpeg);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT);
  EXPECT_LT(s.error_message().size(), 300u);
  // A label with a newline and a terminal escape: escaped in the status and in the log.
  s = add("box\n2026-01-01 00:00:00 info forged\x1B[2J", "r3", jpeg);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT);
  EXPECT_EQ(s.error_message().find('\n'), std::string::npos);
  EXPECT_EQ(s.error_message().find('\x1B'), std::string::npos);
  // A bidi control: refused.
  EXPECT_EQ(add("box\xE2\x80\xAE", "r4", jpeg).error_code(), grpc::INVALID_ARGUMENT);
  // A bad scope label is refused before the image is looked at (here: not an image at all).
  v1::RecognizeRequest rec;
  rec.set_image("not an image");
  rec.add_scope("box");
  rec.add_scope("bad\tlabel");
  v1::RecognizeResponse rr;
  s = server.stub().Recognize(Ctx("").get(), rec, &rr);
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT);
  EXPECT_NE(s.error_message().find("scope[1]"), std::string::npos) << s.error_message();
  // source and robot id: printable text only.
  v1::AddViewRequest src;
  src.set_label("box");
  src.set_request_id("r5");
  src.set_image(jpeg);
  src.set_source("cat\nalog");
  v1::AddViewResponse ar;
  EXPECT_EQ(server.stub().AddView(Ctx("").get(), src, &ar).error_code(), grpc::INVALID_ARGUMENT);
  src.set_source("catalog");
  src.set_robot_id("robot\x1B");
  EXPECT_EQ(server.stub().AddView(Ctx("").get(), src, &ar).error_code(), grpc::INVALID_ARGUMENT);
  // A request id is bound to what it added.
  ASSERT_TRUE(add("box", "bound-1", jpeg).ok());
  EXPECT_TRUE(add("box", "bound-1", jpeg).ok()) << "a retry";
  s = add("graf", "bound-1", jpeg);
  EXPECT_EQ(s.error_code(), grpc::ALREADY_EXISTS);
  EXPECT_NE(s.error_message().find("another label"), std::string::npos) << s.error_message();
  s = add("box", "bound-1", Jpeg(LoadSample("graf1.png")));
  EXPECT_EQ(s.error_code(), grpc::ALREADY_EXISTS);
  // Retrain options beyond the bounds (a 4096 px upscale took 3.2 GB and 12 s a view).
  v1::RetrainRequest rt;
  rt.mutable_features()->set_min_image_side(4096);
  rt.mutable_features()->set_max_image_side(4096);
  auto ctx = Ctx("");
  auto reader = server.stub().Retrain(ctx.get(), rt);
  v1::RetrainProgress msg;
  while (reader->Read(&msg)) {
  }
  s = reader->Finish();
  EXPECT_EQ(s.error_code(), grpc::INVALID_ARGUMENT);
  EXPECT_NE(s.error_message().find("max_image_side is 4096, a retrain allows at most 2048"),
            std::string::npos)
      << s.error_message();
  ASSERT_EQ(server.Stop(), 0);
  const std::string log = server.Log();
  EXPECT_EQ(log.find("\n2026-01-01 00:00:00 info forged"), std::string::npos);
  EXPECT_EQ(log.find('\x1B'), std::string::npos) << "no raw ESC in the log";
}

TEST(Security, PlaintextBeyondLoopbackNeedsInsecure) {
  const std::string db = site->dir + "/refused.db";
  int code = 0;
  const std::string out =
      RunCommand(std::string(ODU_SERVER_BIN) + " --db " + db + " --listen 0.0.0.0:0 2>&1", &code);
  EXPECT_EQ(code, 2) << out;
  EXPECT_NE(out.find("--insecure"), std::string::npos) << out;
  EXPECT_FALSE(fs::exists(db)) << "refused before the database is opened";
  const std::string bad_pem =
      RunCommand(std::string(ODU_SERVER_BIN) + " --db " + db + " --tls-cert " + site->tokens_file +
                     " --tls-key " + site->dir + "/server.key 2>&1",
                 &code);
  EXPECT_EQ(code, 2);
  EXPECT_NE(bad_pem.find("is not a PEM certificate"), std::string::npos) << bad_pem;
}

}  // namespace
}  // namespace odu::testing
