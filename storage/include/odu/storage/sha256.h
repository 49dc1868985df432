// SHA-256 (FIPS 180-4) for the manifest of a model: ModelRecord::sha256 is the digest of its
// tree blob, which CreateModel checks and LoadActiveModel verifies.
#pragma once

#include <string>
#include <string_view>

namespace odu::storage {

// The lowercase hex SHA-256 of `bytes` (64 characters), computed with OpenSSL's EVP interface.
// Runs at memory speed (about 0.5-2 GB/s); safe to call from any thread. Returns "" only when
// OpenSSL fails (out of memory), which matches no digest.
std::string Sha256Hex(std::string_view bytes);

}  // namespace odu::storage
