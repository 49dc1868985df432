#include "byte_io.h"

#include "absl/strings/str_cat.h"

namespace odu::core::internal {

uint64_t Fnv1a64(std::string_view bytes, uint64_t seed) {
  uint64_t h = seed;
  for (unsigned char c : bytes) {
    h ^= c;
    h *= 0x100000001b3ULL;
  }
  return h;
}

void ByteWriter::U32(uint32_t v) {
  for (int i = 0; i < 4; ++i) U8(static_cast<uint8_t>(v >> (8 * i)));
}
void ByteWriter::U64(uint64_t v) {
  for (int i = 0; i < 8; ++i) U8(static_cast<uint8_t>(v >> (8 * i)));
}
void ByteWriter::F32(float v) {
  uint32_t u;
  std::memcpy(&u, &v, 4);
  U32(u);
}
void ByteWriter::F64(double v) {
  uint64_t u;
  std::memcpy(&u, &v, 8);
  U64(u);
}
void ByteWriter::String(std::string_view s) {
  U32(static_cast<uint32_t>(s.size()));
  out_.append(s);
}
std::string ByteWriter::FinishWithChecksum() {
  U64(Fnv1a64(out_));
  return std::move(out_);
}

bool ByteReader::Need(size_t n) {
  if (!ok_ || remaining() < n) {
    ok_ = false;
    return false;
  }
  return true;
}
uint8_t ByteReader::U8() {
  if (!Need(1)) return 0;
  return static_cast<uint8_t>(in_[pos_++]);
}
uint32_t ByteReader::U32() {
  if (!Need(4)) return 0;
  uint32_t v = 0;
  for (int i = 0; i < 4; ++i)
    v |= static_cast<uint32_t>(static_cast<uint8_t>(in_[pos_++])) << (8 * i);
  return v;
}
uint64_t ByteReader::U64() {
  if (!Need(8)) return 0;
  uint64_t v = 0;
  for (int i = 0; i < 8; ++i)
    v |= static_cast<uint64_t>(static_cast<uint8_t>(in_[pos_++])) << (8 * i);
  return v;
}
float ByteReader::F32() {
  uint32_t u = U32();
  float v;
  std::memcpy(&v, &u, 4);
  return v;
}
double ByteReader::F64() {
  uint64_t u = U64();
  double v;
  std::memcpy(&v, &u, 8);
  return v;
}
bool ByteReader::Bytes(void* dst, size_t n) {
  if (!Need(n)) return false;
  std::memcpy(dst, in_.data() + pos_, n);
  pos_ += n;
  return true;
}
std::string_view ByteReader::View(size_t n) {
  if (!Need(n)) return {};
  std::string_view v = in_.substr(pos_, n);
  pos_ += n;
  return v;
}
std::string ByteReader::String() {
  uint32_t n = U32();
  return std::string(View(n));
}

absl::Status VerifyChecksum(std::string_view* bytes, std::string_view what) {
  if (bytes->size() < 8)
    return absl::DataLossError(
        absl::StrCat(std::string(what), ": truncated (", bytes->size(), " bytes)"));
  std::string_view body = bytes->substr(0, bytes->size() - 8);
  ByteReader tail(bytes->substr(bytes->size() - 8));
  uint64_t stored = tail.U64();
  uint64_t actual = Fnv1a64(body);
  if (stored != actual) {
    return absl::DataLossError(absl::StrCat(std::string(what), ": checksum mismatch (stored ",
                                            absl::Hex(stored), ", computed ", absl::Hex(actual),
                                            ")"));
  }
  *bytes = body;
  return absl::OkStatus();
}

}  // namespace odu::core::internal
