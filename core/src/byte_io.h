// Little-endian binary encoding for the model formats, independent of the host byte order.
// Private to odu_core.
#pragma once

#include <cstdint>
#include <cstring>
#include <string>
#include <string_view>

#include "absl/status/status.h"

namespace odu::core::internal {

// FNV-1a, 64 bit: the checksum and option-hash of every format here.
uint64_t Fnv1a64(std::string_view bytes, uint64_t seed = 0xcbf29ce484222325ULL);

class ByteWriter {
 public:
  void U8(uint8_t v) { out_.push_back(static_cast<char>(v)); }
  void U32(uint32_t v);
  void U64(uint64_t v);
  void I32(int32_t v) { U32(static_cast<uint32_t>(v)); }
  void F32(float v);
  void F64(double v);
  void Bytes(const void* data, size_t n) { out_.append(static_cast<const char*>(data), n); }
  // uint32 length, then the bytes.
  void String(std::string_view s);
  const std::string& data() const { return out_; }
  // Appends the FNV-1a checksum of everything written so far and returns the buffer.
  std::string FinishWithChecksum();

 private:
  std::string out_;
};

// Reads what ByteWriter wrote. Every read after the first failure fails too; check ok().
class ByteReader {
 public:
  explicit ByteReader(std::string_view in) : in_(in) {}
  uint8_t U8();
  uint32_t U32();
  uint64_t U64();
  int32_t I32() { return static_cast<int32_t>(U32()); }
  float F32();
  double F64();
  // Copies n bytes to dst; false (and failed) when fewer remain.
  bool Bytes(void* dst, size_t n);
  // A view of the next n bytes (valid while the input lives).
  std::string_view View(size_t n);
  std::string String();
  bool ok() const { return ok_; }
  size_t remaining() const { return in_.size() - pos_; }
  size_t position() const { return pos_; }

 private:
  bool Need(size_t n);
  std::string_view in_;
  size_t pos_ = 0;
  bool ok_ = true;
};

// One option field (model_options.h) in the model formats and the feature hash: int as int32,
// uint64 as uint64, double as float64, bool as one byte (0 or 1).
inline void WriteOption(ByteWriter& w, int v) { w.I32(v); }
inline void WriteOption(ByteWriter& w, uint64_t v) { w.U64(v); }
inline void WriteOption(ByteWriter& w, double v) { w.F64(v); }
inline void WriteOption(ByteWriter& w, bool v) { w.U8(v ? 1 : 0); }
inline void ReadOption(ByteReader& r, int& v) { v = r.I32(); }
inline void ReadOption(ByteReader& r, uint64_t& v) { v = r.U64(); }
inline void ReadOption(ByteReader& r, double& v) { v = r.F64(); }
inline void ReadOption(ByteReader& r, bool& v) { v = r.U8() != 0; }

// Checks and strips the trailing checksum of `bytes`; DATA_LOSS naming `what` when it is wrong.
absl::Status VerifyChecksum(std::string_view* bytes, std::string_view what);

}  // namespace odu::core::internal
