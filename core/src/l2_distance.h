// Squared L2 distance kernels for 128-byte descriptors, exact in integer arithmetic, with a
// runtime choice between AVX-512 VNNI, AVX-512BW, AVX2 and portable scalar code. Every kernel
// returns the same integers, so the choice never changes a result (the vocabulary tree relies
// on this for bit-identical trees across machines). Private to odu_core.
#pragma once

#include <algorithm>
#include <cstdint>

#if defined(__x86_64__) || defined(__i386__)
#include <immintrin.h>
#define ODU_L2_X86 1
#endif

namespace odu::core::internal {

inline constexpr int kL2Dim = 128;

// Largest possible value: 128 * 255^2 = 8'323'200, so uint32 never overflows.
inline uint32_t L2SqScalar(const uint8_t* a, const uint8_t* b) {
  uint32_t sum = 0;
  for (int i = 0; i < kL2Dim; ++i) {
    const int d = static_cast<int>(a[i]) - static_cast<int>(b[i]);
    sum += static_cast<uint32_t>(d * d);
  }
  return sum;
}

// |c|^2, which the VNNI kernel needs per centroid (the others ignore it).
inline uint32_t SquaredNorm(const uint8_t* c) {
  uint32_t sum = 0;
  for (int i = 0; i < kL2Dim; ++i) sum += static_cast<uint32_t>(c[i]) * c[i];
  return sum;
}

// Index of the nearest of `count` (1..256) contiguous 128-byte centroids, lowest index on
// ties; its distance goes to *best_distance unless that is null. norms[k] = SquaredNorm(centroid
// k).
inline int NearestScalar(const uint8_t* q, const uint8_t* centroids, const uint32_t* /*norms*/,
                         int count, uint32_t* best_distance) {
  int best = 0;
  uint32_t best_d = UINT32_MAX;
  for (int k = 0; k < count; ++k) {
    const uint32_t d = L2SqScalar(q, centroids + static_cast<size_t>(k) * kL2Dim);
    if (d < best_d) {
      best_d = d;
      best = k;
    }
  }
  if (best_distance != nullptr) *best_distance = best_d;
  return best;
}

#ifdef ODU_L2_X86
// The differences of uint8 values fit int16 and vpmaddwd sums pairs of their squares into
// int32 exactly, which is why the kernels widen to 16 bit instead of using float.
__attribute__((target("avx2"))) inline uint32_t HorizontalSumAvx2(__m256i v) {
  __m128i s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
  s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0x4e));
  s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0xb1));
  return static_cast<uint32_t>(_mm_cvtsi128_si32(s));
}

__attribute__((target("avx2"))) inline __m256i Widen16Avx2(const uint8_t* p) {
  return _mm256_cvtepu8_epi16(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p)));
}

__attribute__((target("avx2"))) inline uint32_t L2SqAvx2(const uint8_t* a, const uint8_t* b) {
  __m256i acc0 = _mm256_setzero_si256();
  __m256i acc1 = _mm256_setzero_si256();
  for (int i = 0; i < kL2Dim; i += 32) {
    const __m256i d0 = _mm256_sub_epi16(Widen16Avx2(a + i), Widen16Avx2(b + i));
    const __m256i d1 = _mm256_sub_epi16(Widen16Avx2(a + i + 16), Widen16Avx2(b + i + 16));
    acc0 = _mm256_add_epi32(acc0, _mm256_madd_epi16(d0, d0));
    acc1 = _mm256_add_epi32(acc1, _mm256_madd_epi16(d1, d1));
  }
  return HorizontalSumAvx2(_mm256_add_epi32(acc0, acc1));
}

__attribute__((target("avx2"))) inline int NearestAvx2(const uint8_t* q, const uint8_t* centroids,
                                                       const uint32_t* /*norms*/, int count,
                                                       uint32_t* best_distance) {
  // The query stays widened in registers across all centroids.
  __m256i qv[8];
  for (size_t i = 0; i < 8; ++i) qv[i] = Widen16Avx2(q + 16 * i);
  int best = 0;
  uint32_t best_d = UINT32_MAX;
  for (int k = 0; k < count; ++k) {
    const uint8_t* c = centroids + static_cast<size_t>(k) * kL2Dim;
    __m256i acc0 = _mm256_setzero_si256();
    __m256i acc1 = _mm256_setzero_si256();
    for (size_t i = 0; i < 8; i += 2) {
      const __m256i d0 = _mm256_sub_epi16(qv[i], Widen16Avx2(c + 16 * i));
      const __m256i d1 = _mm256_sub_epi16(qv[i + 1], Widen16Avx2(c + 16 * i + 16));
      acc0 = _mm256_add_epi32(acc0, _mm256_madd_epi16(d0, d0));
      acc1 = _mm256_add_epi32(acc1, _mm256_madd_epi16(d1, d1));
    }
    const uint32_t d = HorizontalSumAvx2(_mm256_add_epi32(acc0, acc1));
    if (d < best_d) {
      best_d = d;
      best = k;
    }
  }
  if (best_distance != nullptr) *best_distance = best_d;
  return best;
}

// GCC 12's AVX-512 intrinsics pass _mm*_undefined_*() placeholders that trip -Wuninitialized
// once inlined here (GCC bug 105593, fixed in 13); the warning is about the header, not us.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wuninitialized"
#if !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#endif
__attribute__((target("avx512f,avx512bw"))) inline uint32_t HorizontalSumAvx512(__m512i v) {
  return static_cast<uint32_t>(_mm512_reduce_add_epi32(v));
}

__attribute__((target("avx512f,avx512bw"))) inline __m512i Widen16Avx512(const uint8_t* p) {
  return _mm512_cvtepu8_epi16(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p)));
}

__attribute__((target("avx512f,avx512bw"))) inline uint32_t L2SqAvx512(const uint8_t* a,
                                                                       const uint8_t* b) {
  __m512i acc0 = _mm512_setzero_si512();
  __m512i acc1 = _mm512_setzero_si512();
  for (int i = 0; i < kL2Dim; i += 64) {
    const __m512i d0 = _mm512_sub_epi16(Widen16Avx512(a + i), Widen16Avx512(b + i));
    const __m512i d1 = _mm512_sub_epi16(Widen16Avx512(a + i + 32), Widen16Avx512(b + i + 32));
    acc0 = _mm512_add_epi32(acc0, _mm512_madd_epi16(d0, d0));
    acc1 = _mm512_add_epi32(acc1, _mm512_madd_epi16(d1, d1));
  }
  return HorizontalSumAvx512(_mm512_add_epi32(acc0, acc1));
}

__attribute__((target("avx512f,avx512bw"))) inline int NearestAvx512(const uint8_t* q,
                                                                     const uint8_t* centroids,
                                                                     const uint32_t* /*norms*/,
                                                                     int count,
                                                                     uint32_t* best_distance) {
  const __m512i q0 = Widen16Avx512(q);
  const __m512i q1 = Widen16Avx512(q + 32);
  const __m512i q2 = Widen16Avx512(q + 64);
  const __m512i q3 = Widen16Avx512(q + 96);
  int best = 0;
  uint32_t best_d = UINT32_MAX;
  for (int k = 0; k < count; ++k) {
    const uint8_t* c = centroids + static_cast<size_t>(k) * kL2Dim;
    const __m512i d0 = _mm512_sub_epi16(q0, Widen16Avx512(c));
    const __m512i d1 = _mm512_sub_epi16(q1, Widen16Avx512(c + 32));
    const __m512i d2 = _mm512_sub_epi16(q2, Widen16Avx512(c + 64));
    const __m512i d3 = _mm512_sub_epi16(q3, Widen16Avx512(c + 96));
    const __m512i s01 = _mm512_add_epi32(_mm512_madd_epi16(d0, d0), _mm512_madd_epi16(d1, d1));
    const __m512i s23 = _mm512_add_epi32(_mm512_madd_epi16(d2, d2), _mm512_madd_epi16(d3, d3));
    const uint32_t d = HorizontalSumAvx512(_mm512_add_epi32(s01, s23));
    if (d < best_d) {
      best_d = d;
      best = k;
    }
  }
  if (best_distance != nullptr) *best_distance = best_d;
  return best;
}
// VNNI multiplies uint8 by int8 only, so the centroid is shifted into int8 (c - 128, a sign-bit
// flip) and the shift is folded back in:
//   |q - c|^2 = (|q|^2 - 256 sum(q)) + |c|^2 - 2 sum(q * (c - 128))
// The first term is the same for every centroid; the argmin needs only |c|^2 - 2 dot, which
// costs 2 vpdpbusd per centroid. Four centroids are reduced together to share the shuffles.
__attribute__((target("avx512f,avx512bw,avx512vnni"))) inline __m128i Reduce4Avx512(__m512i a,
                                                                                    __m512i b,
                                                                                    __m512i c,
                                                                                    __m512i d) {
  const __m512i ab = _mm512_add_epi32(_mm512_unpacklo_epi32(a, b), _mm512_unpackhi_epi32(a, b));
  const __m512i cd = _mm512_add_epi32(_mm512_unpacklo_epi32(c, d), _mm512_unpackhi_epi32(c, d));
  const __m512i abcd =
      _mm512_add_epi32(_mm512_unpacklo_epi64(ab, cd), _mm512_unpackhi_epi64(ab, cd));
  const __m256i half =
      _mm256_add_epi32(_mm512_castsi512_si256(abcd), _mm512_extracti64x4_epi64(abcd, 1));
  return _mm_add_epi32(_mm256_castsi256_si128(half), _mm256_extracti128_si256(half, 1));
}

__attribute__((target("avx512f,avx512bw,avx512vnni"))) inline __m512i DotShifted(__m512i q0,
                                                                                 __m512i q1,
                                                                                 const uint8_t* c) {
  const __m512i flip = _mm512_set1_epi8(static_cast<char>(0x80));
  const __m512i c0 = _mm512_xor_si512(_mm512_loadu_si512(c), flip);
  const __m512i c1 = _mm512_xor_si512(_mm512_loadu_si512(c + 64), flip);
  return _mm512_dpbusd_epi32(_mm512_dpbusd_epi32(_mm512_setzero_si512(), q0, c0), q1, c1);
}

// |c_k|^2 - 2 q.c_k for the four centroids k..k+3 (indices past count - 1 repeat the last).
__attribute__((target("avx512f,avx512bw,avx512vnni"))) inline __m128i ScoresOf4(
    __m512i q0, __m512i q1, const uint8_t* centroids, const uint32_t* norms, int k, int count) {
  const int k1 = std::min(k + 1, count - 1), k2 = std::min(k + 2, count - 1),
            k3 = std::min(k + 3, count - 1);
  const __m128i dots =
      Reduce4Avx512(DotShifted(q0, q1, centroids + static_cast<size_t>(k) * kL2Dim),
                    DotShifted(q0, q1, centroids + static_cast<size_t>(k1) * kL2Dim),
                    DotShifted(q0, q1, centroids + static_cast<size_t>(k2) * kL2Dim),
                    DotShifted(q0, q1, centroids + static_cast<size_t>(k3) * kL2Dim));
  const __m128i n = _mm_setr_epi32(static_cast<int>(norms[k]), static_cast<int>(norms[k1]),
                                   static_cast<int>(norms[k2]), static_cast<int>(norms[k3]));
  return _mm_sub_epi32(n, _mm_slli_epi32(dots, 1));
}

__attribute__((target("avx512f,avx512bw,avx512vnni"))) inline int NearestVnni(
    const uint8_t* q, const uint8_t* centroids, const uint32_t* norms, int count,
    uint32_t* best_distance) {
  const __m512i q0 = _mm512_loadu_si512(q);
  const __m512i q1 = _mm512_loadu_si512(q + 64);
  int best = 0;
  int32_t best_score;
  if (count <= 16) {
    // Scores stay in one register and the argmin is branch-free: a data-dependent branch per
    // centroid mispredicts about every other time on real data.
    __m512i v = _mm512_set1_epi32(INT32_MAX);
    v = _mm512_inserti32x4(v, ScoresOf4(q0, q1, centroids, norms, 0, count), 0);
    if (count > 4) v = _mm512_inserti32x4(v, ScoresOf4(q0, q1, centroids, norms, 4, count), 1);
    if (count > 8) v = _mm512_inserti32x4(v, ScoresOf4(q0, q1, centroids, norms, 8, count), 2);
    if (count > 12) v = _mm512_inserti32x4(v, ScoresOf4(q0, q1, centroids, norms, 12, count), 3);
    best_score = _mm512_reduce_min_epi32(v);
    // Padding lanes repeat the last centroid or hold INT32_MAX, so the first minimum is the
    // lowest real index.
    best = __builtin_ctz(_mm512_cmpeq_epi32_mask(v, _mm512_set1_epi32(best_score)));
  } else {
    int32_t scores[256 + 3];
    for (int k = 0; k < count; k += 4) {
      _mm_storeu_si128(reinterpret_cast<__m128i*>(scores + k),
                       ScoresOf4(q0, q1, centroids, norms, k, count));
    }
    for (int k = 1; k < count; ++k) {
      if (scores[k] < scores[best]) best = k;
    }
    best_score = scores[best];
  }
  if (best_distance == nullptr) return best;
  // |q|^2 - 256 sum(q) = sum(q * (q - 128)) - 128 sum(q), by the same shift.
  const __m512i self = DotShifted(q0, q1, q);
  const __m512i sad = _mm512_add_epi64(_mm512_sad_epu8(q0, _mm512_setzero_si512()),
                                       _mm512_sad_epu8(q1, _mm512_setzero_si512()));
  const int32_t sum_q = static_cast<int32_t>(_mm512_reduce_add_epi64(sad));
  const int32_t base = _mm512_reduce_add_epi32(self) - 128 * sum_q;
  *best_distance = static_cast<uint32_t>(base + best_score);
  return best;
}
#pragma GCC diagnostic pop
#endif  // ODU_L2_X86

struct L2Kernels {
  const char* name;
  uint32_t (*l2sq)(const uint8_t* a, const uint8_t* b);
  int (*nearest)(const uint8_t* q, const uint8_t* centroids, const uint32_t* norms, int count,
                 uint32_t* best_distance);
};

inline constexpr L2Kernels kL2Scalar = {"scalar", &L2SqScalar, &NearestScalar};
#ifdef ODU_L2_X86
inline constexpr L2Kernels kL2Avx2 = {"avx2", &L2SqAvx2, &NearestAvx2};
inline constexpr L2Kernels kL2Avx512 = {"avx512bw", &L2SqAvx512, &NearestAvx512};
inline constexpr L2Kernels kL2Vnni = {"avx512vnni", &L2SqAvx512, &NearestVnni};

inline bool CpuHasAvx512Bw() {
  return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw");
}
inline bool CpuHasAvx512Vnni() { return CpuHasAvx512Bw() && __builtin_cpu_supports("avx512vnni"); }
#endif

// The fastest kernels this CPU runs, chosen once.
inline const L2Kernels& BestL2Kernels() {
  static const L2Kernels* const best = [] {
#ifdef ODU_L2_X86
    __builtin_cpu_init();
    if (CpuHasAvx512Vnni()) return &kL2Vnni;
    if (CpuHasAvx512Bw()) return &kL2Avx512;
    if (__builtin_cpu_supports("avx2")) return &kL2Avx2;
#endif
    return &kL2Scalar;
  }();
  return *best;
}

// Every kernel set this CPU can run (scalar first); for tests and benchmarks.
inline int SupportedL2Kernels(const L2Kernels** out) {
  int n = 0;
  out[n++] = &kL2Scalar;
#ifdef ODU_L2_X86
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx2")) out[n++] = &kL2Avx2;
  if (CpuHasAvx512Bw()) out[n++] = &kL2Avx512;
  if (CpuHasAvx512Vnni()) out[n++] = &kL2Vnni;
#endif
  return n;
}

}  // namespace odu::core::internal
