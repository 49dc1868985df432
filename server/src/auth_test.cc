#include "auth.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <filesystem>
#include <fstream>
#include <thread>

#include "absl/strings/ascii.h"
#include "absl/strings/str_cat.h"
#include "odu/storage/sha256.h"

namespace odu::server {
namespace {

using ::testing::HasSubstr;
using ::testing::Not;

TEST(Roles, EveryMethodNeedsTheRoleTheIssueNames) {
  for (const char* m : {"Recognize", "ListObjects", "GetObject", "GetStats", "GetViewImage"}) {
    EXPECT_EQ(RequiredRole(m), Role::kReader) << m;
  }
  EXPECT_EQ(RequiredRole("AddView"), Role::kRobot);
  for (const char* m : {"Retrain", "CancelRetrain", "DeleteView", "DeleteObject", "Backup"}) {
    EXPECT_EQ(RequiredRole(m), Role::kAdmin) << m;
  }
  EXPECT_EQ(RequiredRole("Check"), std::nullopt);
  EXPECT_EQ(RequiredRole("recognize"), std::nullopt);
  for (Role r : {Role::kReader, Role::kRobot, Role::kAdmin}) EXPECT_EQ(ParseRole(RoleName(r)), r);
  EXPECT_EQ(ParseRole("Admin"), std::nullopt);
}

TEST(BearerToken, TakesTheSchemeInAnyCase) {
  EXPECT_EQ(BearerToken("Bearer abc"), "abc");
  EXPECT_EQ(BearerToken("bearer  abc "), "abc");
  EXPECT_EQ(BearerToken("BEARER x"), "x");
  EXPECT_EQ(BearerToken("Basic abc"), std::nullopt);
  EXPECT_EQ(BearerToken("Bearer "), std::nullopt);
  EXPECT_EQ(BearerToken("Bearer    "), std::nullopt);
  EXPECT_EQ(BearerToken("abc"), std::nullopt);
}

TEST(TokenTable, TakesACommentAfterTheHash) {
  absl::StatusOr<TokenTable> t = TokenTable::Parse(
      TokenFileLine("ops", Role::kAdmin, "secret-b") + "  # the admin\n", "tokens.tsv");
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_EQ(t->tokens(), 1u);
}

TEST(TokenTable, ParsesCommentsAndCrlf) {
  const std::string text =
      absl::StrCat("# site tokens\n\n", TokenFileLine("robot-7", Role::kRobot, "secret-a"), "\n",
                   TokenFileLine("ops", Role::kAdmin, "secret-b"), "\r\n", "cam-3\treader\tx509\n");
  absl::StatusOr<TokenTable> t = TokenTable::Parse(text, "tokens.tsv");
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_EQ(t->tokens(), 2u);
  EXPECT_EQ(t->certificates(), 1u);
  std::optional<Identity> a = t->FindToken("secret-a");
  ASSERT_TRUE(a);
  EXPECT_EQ(a->name, "robot-7");
  EXPECT_EQ(a->role, Role::kRobot);
  EXPECT_EQ(a->via, "token");
  ASSERT_TRUE(t->FindToken("secret-b"));
  EXPECT_EQ(t->FindToken("secret-b")->role, Role::kAdmin);
  EXPECT_FALSE(t->FindToken("secret-c"));
  EXPECT_FALSE(t->FindToken(""));
  // A hash is not a token: sending the file's line back does not authenticate.
  EXPECT_FALSE(t->FindToken(storage::Sha256Hex("secret-a")));
  std::optional<Identity> c = t->FindCertificate("cam-3");
  ASSERT_TRUE(c);
  EXPECT_EQ(c->role, Role::kReader);
  EXPECT_EQ(c->via, "certificate");
  EXPECT_FALSE(t->FindCertificate("robot-7")) << "a token's name is not a certificate's";
  EXPECT_FALSE(t->FindToken("x509"));
}

TEST(TokenTable, RefusesBadLinesNamingTheLineButNotItsContent) {
  const std::string hash = storage::Sha256Hex("t");
  struct Case {
    std::string text, why;
  };
  for (const Case& c : std::vector<Case>{
           {"a reader " + hash + "\n", "1 TAB-separated fields"},
           {"a\treader\n", "2 TAB-separated fields"},
           {"\n\na\tsuper\t" + hash + "\n", "line 3: role is not"},
           {"a b\treader\t" + hash + "\n", "[A-Za-z0-9._@-]"},
           {"\treader\t" + hash + "\n", "must be 1..64"},
           {std::string(65, 'n') + "\treader\t" + hash + "\n", "must be 1..64"},
           {"a\treader\tmy-plain-token\n", "never the tokens"},
           {"a\treader\t" + absl::AsciiStrToUpper(hash) + "\n", "lowercase hex"},
           {"a\treader\t" + hash + "\na\tadmin\tx509\n", "line 2: name a appears twice"},
       }) {
    absl::StatusOr<TokenTable> t = TokenTable::Parse(c.text, "f.tsv");
    ASSERT_FALSE(t.ok()) << c.text;
    EXPECT_EQ(t.status().code(), absl::StatusCode::kInvalidArgument);
    EXPECT_THAT(t.status().message(), HasSubstr("f.tsv line "));
    EXPECT_THAT(t.status().message(), HasSubstr(c.why)) << c.text;
    EXPECT_THAT(t.status().message(), Not(HasSubstr("my-plain-token")));
  }
}

TEST(TokenFile, ReloadsWhenTheFileChangesAndKeepsTheOldTableWhenTheNewOneIsBad) {
  const std::string dir = ::testing::TempDir() + "/tokens_" + std::to_string(::getpid());
  std::filesystem::create_directories(dir);
  const std::string path = dir + "/tokens.tsv";
  std::ofstream(path) << TokenFileLine("one", Role::kReader, "t1") << "\n";
  absl::StatusOr<std::unique_ptr<TokenFile>> f = TokenFile::Open(path);
  ASSERT_TRUE(f.ok()) << f.status();
  EXPECT_TRUE((*f)->table()->FindToken("t1"));
  bool changed = true;
  ASSERT_TRUE((*f)->Reload(false, &changed).ok());
  EXPECT_FALSE(changed) << "an unchanged file is not re-read";

  // A new version through a rename (how secrets are mounted and edited): another inode.
  std::ofstream(path + ".new") << TokenFileLine("two", Role::kAdmin, "t2") << "\n";
  std::filesystem::rename(path + ".new", path);
  ASSERT_TRUE((*f)->Reload(false, &changed).ok());
  EXPECT_TRUE(changed);
  EXPECT_FALSE((*f)->table()->FindToken("t1")) << "a removed token is refused at once";
  EXPECT_TRUE((*f)->table()->FindToken("t2"));

  std::ofstream(path + ".new") << "two\tadmin\tnot-a-hash\n";
  std::filesystem::rename(path + ".new", path);
  absl::Status s = (*f)->Reload(false, &changed);
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_FALSE(changed);
  EXPECT_TRUE((*f)->table()->FindToken("t2")) << "a broken edit keeps the table in use";
  ASSERT_TRUE((*f)->Reload(false, &changed).ok()) << "reported once, not on every poll";

  std::filesystem::remove(path);
  EXPECT_EQ((*f)->Reload(true, &changed).code(), absl::StatusCode::kNotFound);
  EXPECT_TRUE((*f)->table()->FindToken("t2"));
  EXPECT_EQ(TokenFile::Open(path).status().code(), absl::StatusCode::kNotFound);
  std::filesystem::remove_all(dir);
}

TEST(NewToken, IsLongRandomAndUrlSafe) {
  absl::StatusOr<std::string> a = NewToken(), b = NewToken();
  ASSERT_TRUE(a.ok() && b.ok());
  EXPECT_EQ(a->size(), 4u + 43u);
  EXPECT_NE(*a, *b);
  EXPECT_EQ(a->substr(0, 4), "odu_");
  for (char c : a->substr(4)) {
    EXPECT_TRUE(std::isalnum(static_cast<unsigned char>(c)) || c == '-' || c == '_') << *a;
  }
  // The line it makes parses back to the same identity.
  absl::StatusOr<TokenTable> t =
      TokenTable::Parse(TokenFileLine("robot-1", Role::kRobot, *a) + "\n", "x");
  ASSERT_TRUE(t.ok()) << t.status();
  EXPECT_EQ(t->FindToken(*a)->name, "robot-1");
}

}  // namespace
}  // namespace odu::server
