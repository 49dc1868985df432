#include "odu/storage/sha256.h"

#include <gtest/gtest.h>

#include <string>

namespace odu::storage {
namespace {

// FIPS 180-4 examples (NIST CSRC "SHA256.pdf").
TEST(Sha256HexTest, KnownVectors) {
  EXPECT_EQ(Sha256Hex(""), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
  EXPECT_EQ(Sha256Hex("abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
  EXPECT_EQ(Sha256Hex("abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq"),
            "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
}

TEST(Sha256HexTest, BinaryInputWithZeros) {
  const std::string bytes("\0\x01\xff\0", 4);
  const std::string digest = Sha256Hex(bytes);
  EXPECT_EQ(digest.size(), 64u);
  EXPECT_NE(digest, Sha256Hex(std::string("\0\x01\xff", 3)));  // the trailing zero counts
}

}  // namespace
}  // namespace odu::storage
