#include "auth.h"

#include <openssl/crypto.h>
#include <sys/random.h>
#include <sys/stat.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <fstream>
#include <sstream>
#include <system_error>

#include "absl/container/flat_hash_set.h"
#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"
#include "odu/storage/sha256.h"

namespace odu::server {
namespace {

// Debian's Abseil has its own string_view (not std::string_view).
absl::string_view A(std::string_view s) { return {s.data(), s.size()}; }
std::string_view S(absl::string_view s) { return {s.data(), s.size()}; }

// The tokens file's hash field: SHA-256 as storage::Sha256Hex writes it (64 lowercase hex).
bool IsLowerHexSha256(std::string_view hex) {
  return hex.size() == 64 && std::all_of(hex.begin(), hex.end(), [](char c) {
           return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f');
         });
}

}  // namespace

const char* RoleName(Role role) {
  switch (role) {
    case Role::kReader:
      return "reader";
    case Role::kRobot:
      return "robot";
    case Role::kAdmin:
      return "admin";
  }
  return "?";
}

std::optional<Role> ParseRole(std::string_view name) {
  if (name == "reader") return Role::kReader;
  if (name == "robot") return Role::kRobot;
  if (name == "admin") return Role::kAdmin;
  return std::nullopt;
}

std::optional<Role> RequiredRole(std::string_view method) {
  static constexpr std::pair<std::string_view, Role> kMethods[] = {
      {"Recognize", Role::kReader},   {"ListObjects", Role::kReader},  {"GetObject", Role::kReader},
      {"GetStats", Role::kReader},    {"GetViewImage", Role::kReader}, {"AddView", Role::kRobot},
      {"Retrain", Role::kAdmin},      {"CancelRetrain", Role::kAdmin}, {"DeleteView", Role::kAdmin},
      {"DeleteObject", Role::kAdmin}, {"Backup", Role::kAdmin},
  };
  for (const auto& [name, role] : kMethods) {
    if (name == method) return role;
  }
  return std::nullopt;
}

std::optional<std::string_view> BearerToken(std::string_view authorization) {
  constexpr std::string_view kScheme = "bearer ";
  if (authorization.size() <= kScheme.size() ||
      !absl::EqualsIgnoreCase(A(authorization.substr(0, kScheme.size())), A(kScheme))) {
    return std::nullopt;
  }
  std::string_view token = authorization.substr(kScheme.size());
  while (!token.empty() && token.front() == ' ') token.remove_prefix(1);
  while (!token.empty() && token.back() == ' ') token.remove_suffix(1);
  if (token.empty()) return std::nullopt;
  return token;
}

absl::Status CheckIdentityName(std::string_view name) {
  if (name.empty() || name.size() > 64) {
    return absl::InvalidArgumentError(
        absl::StrCat("name is ", name.size(), " bytes, must be 1..64"));
  }
  for (char c : name) {
    if (!absl::ascii_isalnum(static_cast<unsigned char>(c)) && c != '.' && c != '_' && c != '-' &&
        c != '@') {
      return absl::InvalidArgumentError(
          absl::StrCat("name has a character other than [A-Za-z0-9._@-] (byte 0x",
                       absl::Hex(static_cast<unsigned char>(c), absl::kZeroPad2), ")"));
    }
  }
  return absl::OkStatus();
}

absl::StatusOr<TokenTable> TokenTable::Parse(std::string_view text, std::string_view source) {
  TokenTable t;
  absl::flat_hash_set<std::string> names;
  int line_no = 0;
  for (absl::string_view line_a : absl::StrSplit(A(text), '\n')) {
    std::string_view line = S(line_a);
    ++line_no;
    if (const size_t hash = line.find('#'); hash != std::string_view::npos) {
      line = line.substr(0, hash);
    }
    line = S(absl::StripTrailingAsciiWhitespace(A(line)));  // also the \r of CRLF files
    if (absl::StripAsciiWhitespace(A(line)).empty()) continue;
    auto fail = [&](const std::string& why) {
      return absl::InvalidArgumentError(absl::StrCat(A(source), " line ", line_no, ": ", why));
    };
    std::vector<std::string_view> f;
    for (absl::string_view field : absl::StrSplit(A(line), '\t')) f.push_back(S(field));
    if (f.size() != 3) {
      return fail(absl::StrCat("has ", f.size(),
                               " TAB-separated fields, needs 3: NAME, ROLE, SHA256 or x509"));
    }
    if (absl::Status s = CheckIdentityName(f[0]); !s.ok()) return fail(std::string(s.message()));
    const std::optional<Role> role = ParseRole(f[1]);
    if (!role) return fail("role is not reader, robot or admin");
    if (!names.insert(std::string(f[0])).second) {
      return fail(absl::StrCat("name ", A(f[0]), " appears twice"));
    }
    if (f[2] == "x509") {
      t.certificates_.push_back({std::string(f[0]), *role, "certificate"});
      continue;
    }
    if (!IsLowerHexSha256(f[2])) {
      return fail(
          "third field is neither x509 nor a SHA-256 in lowercase hex (64 characters); "
          "the file holds hashes of tokens, never the tokens (odufinder token new)");
    }
    t.tokens_.push_back({std::string(f[0]), *role, std::string(f[2])});
  }
  return t;
}

std::optional<Identity> TokenTable::FindToken(std::string_view token) const {
  const std::string digest = storage::Sha256Hex(token);
  if (digest.size() != 64) return std::nullopt;  // OpenSSL failed
  const TokenEntry* found = nullptr;
  for (const TokenEntry& e : tokens_) {
    // Every entry is compared, whatever matched before: the time does not depend on where
    // (or whether) the token is in the table.
    const bool same = CRYPTO_memcmp(e.sha256.data(), digest.data(), digest.size()) == 0;
    if (same && found == nullptr) found = &e;
  }
  if (found == nullptr) return std::nullopt;
  return Identity{found->name, found->role, "token"};
}

std::optional<Identity> TokenTable::FindCertificate(std::string_view common_name) const {
  for (const Identity& i : certificates_) {
    if (i.name == common_name) return i;
  }
  return std::nullopt;
}

bool SameSecret(std::string_view a, std::string_view b) {
  return a.size() == b.size() && CRYPTO_memcmp(a.data(), b.data(), a.size()) == 0;
}

absl::StatusOr<FileStamp> FileStampOf(const std::string& path, std::string_view what) {
  struct stat st {};
  if (::stat(path.c_str(), &st) != 0) {
    return absl::NotFoundError(absl::StrCat("cannot stat ", std::string(what), " ", path, ": ",
                                            std::generic_category().message(errno)));
  }
  return FileStamp{static_cast<int64_t>(st.st_size),
                   static_cast<int64_t>(st.st_mtim.tv_sec) * 1000000000 + st.st_mtim.tv_nsec,
                   static_cast<uint64_t>(st.st_ino)};
}

absl::StatusOr<std::unique_ptr<TokenFile>> TokenFile::Open(const std::string& path) {
  std::unique_ptr<TokenFile> f(new TokenFile(path));
  bool changed = false;
  if (absl::Status s = f->Reload(true, &changed); !s.ok()) return s;
  return f;
}

std::shared_ptr<const TokenTable> TokenFile::table() const {
  core::MutexLock lock(&mu_);
  return table_;
}

absl::Status TokenFile::Reload(bool force, bool* changed) {
  *changed = false;
  absl::StatusOr<FileStamp> stamp = FileStampOf(path_, "tokens file");
  if (!stamp.ok()) return stamp.status();
  if (!force && *stamp == stamp_) return absl::OkStatus();
  std::ifstream in(path_, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat("cannot read tokens file ", path_));
  std::ostringstream text;
  text << in.rdbuf();
  absl::StatusOr<TokenTable> t = TokenTable::Parse(text.str(), path_);
  // Remembered even when invalid, so that a broken file is reported once, not every second;
  // the next change is read again.
  stamp_ = *stamp;
  if (!t.ok()) return t.status();
  {
    core::MutexLock lock(&mu_);
    table_ = std::make_shared<const TokenTable>(*std::move(t));
  }
  *changed = true;
  return absl::OkStatus();
}

absl::StatusOr<std::string> NewToken() {
  uint8_t raw[32];
  size_t got = 0;
  while (got < sizeof(raw)) {
    const ssize_t n = getrandom(raw + got, sizeof(raw) - got, 0);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0)
      return absl::InternalError(
          absl::StrCat("getrandom: ", std::generic_category().message(errno)));
    got += static_cast<size_t>(n);
  }
  static constexpr char kAlphabet[] =
      "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_";
  std::string token = "odu_";
  // base64url without padding: 32 bytes = 256 bits -> 43 characters.
  uint32_t acc = 0;
  int bits = 0;
  for (uint8_t b : raw) {
    acc = (acc << 8) | b;
    bits += 8;
    while (bits >= 6) {
      bits -= 6;
      token += kAlphabet[(acc >> bits) & 63];
    }
  }
  if (bits > 0) token += kAlphabet[(acc << (6 - bits)) & 63];
  OPENSSL_cleanse(raw, sizeof(raw));
  return token;
}

std::string TokenFileLine(std::string_view name, Role role, std::string_view token) {
  return absl::StrCat(A(name), "\t", RoleName(role), "\t", storage::Sha256Hex(token));
}

}  // namespace odu::server
