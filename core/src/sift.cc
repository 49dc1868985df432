#include "sift.h"

#include <algorithm>
#include <bit>
#include <cfloat>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <opencv2/core/utility.hpp>

#include "absl/strings/str_cat.h"

// The hot loops are plain loops over arrays that the compiler vectorizes (sift.cc is built with
// -O3 -fno-math-errno -fno-trapping-math, core/CMakeLists.txt); with GCC or Clang on x86-64 each is
// compiled for AVX-512, AVX2 and the SSE2 baseline, and the loader picks one for the CPU it runs on
// (ifunc).
#if defined(__x86_64__) && defined(__has_attribute)
#if __has_attribute(target_clones)
#define ODU_SIMD_CLONES __attribute__((target_clones("avx512f", "avx2", "default")))
#endif
#endif
#ifndef ODU_SIMD_CLONES
#define ODU_SIMD_CLONES
#endif

namespace odu::core::internal {

// The kernels: external linkage, for the loader's per-CPU choice.
namespace sift_kernels {

constexpr int kGridWidth = 4;  // the descriptor's 4x4 cells
constexpr int kGridBins = 8;   // of 8 orientations
constexpr int kGridHalf = kGridWidth / 2;

// out[x] = k[0] * c[x] + sum_i k[i] * (up[i-1][x] + down[i-1][x]): a column pass of a
// symmetric kernel of radius `half`.
ODU_SIMD_CLONES void BlurColumns(const float* const* up, const float* const* down, const float* c,
                                 const float* k, int half, int n, float* out) {
  // Tap by tap over the row (a row fits in the first-level cache): blocks of 32 outputs summed
  // in registers over every tap measured 1.4x slower for the whole extraction here.
  const float k0 = k[0];
  for (int x = 0; x < n; ++x) out[x] = k0 * c[x];
  for (int i = 1; i <= half; ++i) {
    const float ki = k[i];
    const float* u = up[i - 1];
    const float* d = down[i - 1];
    for (int x = 0; x < n; ++x) out[x] += ki * (u[x] + d[x]);
  }
}

// out[x] = k[0] * p[x] + sum_i k[i] * (p[x-i] + p[x+i]), `p` padded by `half` on both sides.
ODU_SIMD_CLONES void BlurRow(const float* p, const float* k, int half, int n, float* out) {
  const float k0 = k[0];
  for (int x = 0; x < n; ++x) out[x] = k0 * p[x];
  for (int i = 1; i <= half; ++i) {
    const float ki = k[i];
    const float* l = p - i;
    const float* r = p + i;
    for (int x = 0; x < n; ++x) out[x] += ki * (l[x] + r[x]);
  }
}

ODU_SIMD_CLONES void Subtract(const float* a, const float* b, int n, float* out) {
  for (int x = 0; x < n; ++x) out[x] = a[x] - b[x];
}

// flags[c] = 1 where the DoG value at row `rows[4]`, column c (c0 <= c < c1) exceeds `thr` in
// magnitude and is a maximum (positive) or minimum (negative) of its 26 neighbours, ties
// allowed as in OpenCV (v >= the maximum of the 3x3x3 cube it is the centre of). `rows`: the
// previous scale's rows r-1, r, r+1, then this scale's, then the next scale's; `colmax` and
// `colmin` hold a row's floats, for the cube's column maxima and minima.
ODU_SIMD_CLONES void ExtremaRow(const float* const* rows, int c0, int c1, float thr,
                                float* __restrict colmax, float* __restrict colmin,
                                uint8_t* __restrict flags) {
  const float *r0 = rows[0], *r1 = rows[1], *r2 = rows[2], *r3 = rows[3], *r4 = rows[4];
  const float *r5 = rows[5], *r6 = rows[6], *r7 = rows[7], *r8 = rows[8];
  for (int c = c0 - 1; c < c1 + 1; ++c) {  // the 9 values of each column
    float mx = r0[c], mn = r0[c];
    for (const float v : {r1[c], r2[c], r3[c], r4[c], r5[c], r6[c], r7[c], r8[c]}) {
      mx = mx > v ? mx : v;
      mn = mn < v ? mn : v;
    }
    colmax[c] = mx;
    colmin[c] = mn;
  }
  for (int c = c0; c < c1; ++c) {
    const float v = r4[c];
    float mx = colmax[c - 1] > colmax[c] ? colmax[c - 1] : colmax[c];
    mx = mx > colmax[c + 1] ? mx : colmax[c + 1];
    float mn = colmin[c - 1] < colmin[c] ? colmin[c - 1] : colmin[c];
    mn = mn < colmin[c + 1] ? mn : colmin[c + 1];
    flags[c] = static_cast<uint8_t>(((v > thr) & (v >= mx)) | ((v < -thr) & (v <= mn)));
  }
}

// One row i of an orientation histogram's window, columns x0 .. x0 + n - 1 (inside the image):
// each sample's gradient and the exponent of its Gaussian weight, (i^2 + j^2) * expf_scale.
ODU_SIMD_CLONES void OrientationRow(const float* row, const float* above, const float* below,
                                    int x0, int j0, int n, int i, float expf_scale,
                                    float* __restrict dx, float* __restrict dy,
                                    float* __restrict w) {
  for (int t = 0; t < n; ++t) {
    const int x = x0 + t, j = j0 + t;
    dx[t] = row[x + 1] - row[x - 1];
    dy[t] = above[x] - below[x];
    w[t] = static_cast<float>(i * i + j * j) * expf_scale;
  }
}

// exp(x) for x <= 0 (smaller values read as -87, whose exp is ~1e-38): exp(r) * 2^n with
// |r| <= ln2 / 2 and a degree-6 Taylor polynomial, relative error ~1.2e-7 (float's epsilon).
inline float ExpNonPositive(float x) {
  x = x < -87.0f ? -87.0f : x;
  const float t = x * 1.44269504088896341f + 0.5f;
  int n = static_cast<int>(t);
  n -= static_cast<float>(n) > t ? 1 : 0;  // floor
  const float nf = static_cast<float>(n);
  const float r = (x - nf * 0.693359375f) - nf * -2.12194440e-4f;
  float p = 1.0f / 720.0f;
  p = p * r + 1.0f / 120.0f;
  p = p * r + 1.0f / 24.0f;
  p = p * r + 1.0f / 6.0f;
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  return p * std::bit_cast<float>((n + 127) << 23);
}

// atan2(y, x) in degrees in [0, 360], to ~0.01 degree: the minimax polynomial OpenCV's
// fastAtan2 uses, without branches.
inline float Atan2Degrees(float y, float x) {
  const float ax = std::fabs(x), ay = std::fabs(y);
  const bool steep = ay > ax;
  const float c = (steep ? ax : ay) / ((steep ? ay : ax) + static_cast<float>(DBL_EPSILON));
  const float c2 = c * c;
  constexpr float kDeg = 57.2957795130823f;
  float a = (((-0.04432655554792128f * kDeg * c2 + 0.1555786518463281f * kDeg) * c2 +
              -0.3258083974640975f * kDeg) *
                 c2 +
             0.9997878412794807f * kDeg) *
            c;
  a = steep ? 90.0f - a : a;
  a = x < 0 ? 180.0f - a : a;
  a = y < 0 ? 360.0f - a : a;
  return a;
}

// For n gradient samples: the orientation in degrees and the magnitude times exp(w).
ODU_SIMD_CLONES void Gradients(const float* __restrict dx, const float* __restrict dy,
                               const float* __restrict w, int n, float* __restrict ori,
                               float* __restrict weighted_mag) {
  for (int k = 0; k < n; ++k) {
    ori[k] = Atan2Degrees(dy[k], dx[k]);
    weighted_mag[k] = std::sqrt(dx[k] * dx[k] + dy[k] * dy[k]) * ExpNonPositive(w[k]);
  }
}

// One row i of a descriptor's window, columns px + j0 .. px + j0 + n - 1 (inside the image):
// each sample's gradient, its place in the 4x4 grid rotated by the keypoint's angle
// (calcSIFTDescriptor's rbin, cbin), the exponent of its Gaussian weight, and whether it falls
// in the grid (1) or not (0, its bins set to 0).
ODU_SIMD_CLONES void DescriptorRow(const float* __restrict row, const float* __restrict above,
                                   const float* __restrict below, int px, int j0, int n, float fi,
                                   float cos_t, float sin_t, float exp_scale, float* __restrict dx,
                                   float* __restrict dy, float* __restrict rbin,
                                   float* __restrict cbin, float* __restrict w,
                                   float* __restrict valid) {
  constexpr float kHalf = kGridHalf - 0.5f;
  for (int t = 0; t < n; ++t) {
    const int c = px + j0 + t;
    const float fj = static_cast<float>(j0 + t);
    const float c_rot = fj * cos_t - fi * sin_t;
    const float r_rot = fj * sin_t + fi * cos_t;
    const float rb = r_rot + kHalf;
    const float cb = c_rot + kHalf;
    const bool in = (rb > -1) & (rb < kGridWidth) & (cb > -1) & (cb < kGridWidth);
    dx[t] = row[c + 1] - row[c - 1];
    dy[t] = above[c] - below[c];
    rbin[t] = in ? rb : 0.0f;
    cbin[t] = in ? cb : 0.0f;
    w[t] = (c_rot * c_rot + r_rot * r_rot) * exp_scale;
    valid[t] = in ? 1.0f : 0.0f;
  }
}

// Each sample's trilinear votes into the (4+2) x (4+2) x (8+2) histogram: the first bin's
// index, and the 8 votes (v0..v7, one array per corner), as calcSIFTDescriptor computes them;
// 0 for samples outside the grid.
ODU_SIMD_CLONES void DescriptorVotes(
    const float* __restrict rbin, const float* __restrict cbin, const float* __restrict sample_ori,
    const float* __restrict weighted_mag, const float* __restrict valid, int n, float ori,
    float bins_per_rad, int* __restrict first, float* __restrict v0, float* __restrict v1,
    float* __restrict v2, float* __restrict v3, float* __restrict v4, float* __restrict v5,
    float* __restrict v6, float* __restrict v7) {
  constexpr int d = kGridWidth, nb = kGridBins;
  for (int k = 0; k < n; ++k) {
    float rb = rbin[k], cb = cbin[k];
    float ob = (sample_ori[k] - ori) * bins_per_rad;
    const float mag = weighted_mag[k] * valid[k];
    const float fr = std::floor(rb), fc = std::floor(cb);
    float fo = std::floor(ob);
    rb -= fr;
    cb -= fc;
    ob -= fo;
    fo = fo < 0 ? fo + nb : fo;
    fo = fo >= nb ? fo - nb : fo;
    const float v_r1 = mag * rb, v_r0 = mag - v_r1;
    const float v_rc11 = v_r1 * cb, v_rc10 = v_r1 - v_rc11;
    const float v_rc01 = v_r0 * cb, v_rc00 = v_r0 - v_rc01;
    const float v_rco111 = v_rc11 * ob, v_rco110 = v_rc11 - v_rco111;
    const float v_rco101 = v_rc10 * ob, v_rco100 = v_rc10 - v_rco101;
    const float v_rco011 = v_rc01 * ob, v_rco010 = v_rc01 - v_rco011;
    const float v_rco001 = v_rc00 * ob, v_rco000 = v_rc00 - v_rco001;
    first[k] = static_cast<int>(((fr + 1) * (d + 2) + fc + 1) * (nb + 2) + fo);  // exact
    v0[k] = v_rco000;
    v1[k] = v_rco001;
    v2[k] = v_rco010;
    v3[k] = v_rco011;
    v4[k] = v_rco100;
    v5[k] = v_rco101;
    v6[k] = v_rco110;
    v7[k] = v_rco111;
  }
}

}  // namespace sift_kernels

namespace {

namespace kern = sift_kernels;

constexpr int kLayers = 3;          // scales an octave (nOctaveLayers)
constexpr float kInitSigma = 0.5f;  // blur assumed in the input
constexpr int kBorder = 5;          // no extrema this close to an octave's edge
constexpr int kMaxInterpSteps = 5;  // sub-pixel refinement
constexpr int kOriBins = 36;        // orientation histogram
constexpr float kOriSigmaFactor = 1.5f;
constexpr float kOriRadius = 3 * kOriSigmaFactor;
constexpr float kOriPeakRatio = 0.8f;
constexpr int kDescWidth = kern::kGridWidth;
constexpr int kDescBins = kern::kGridBins;
constexpr float kDescSclFactor = 3.0f;
constexpr float kDescMagThr = 0.2f;
constexpr float kDescIntFactor = 512.0f;

// Buffers kept per thread and reused: after the first image of a size, a call allocates
// (almost) nothing.
struct Workspace {
  std::vector<cv::Mat> gauss;  // octaves x (kLayers + 3)
  std::vector<cv::Mat> dog;    // octaves x (kLayers + 2)
  cv::Mat input, base, tmp;
  std::vector<float> pad;
  std::vector<const float*> up, down;
  std::vector<uint8_t> flags;
  std::vector<float> colmax, colmin;
  std::vector<float> dx, dy, w, rbin, cbin, ori, mag, valid, votes;
  std::vector<int> idx;
};

Workspace& ThreadWorkspace() {
  thread_local Workspace ws;
  return ws;
}

// body(begin, end) over [0, n) in chunks of `grain` (at least), on cv::parallel_for_'s threads
// (cv::setNumThreads: the server's --opencv-threads, 1 by default, runs it in the calling
// thread alone). Each piece's result must not depend on how the range was cut: the answer is
// the same for any number of threads.
template <typename Body>
void ParallelFor(int n, int grain, const Body& body) {
  if (n <= 0) return;
  const int pieces = std::max(1, n / std::max(1, grain));
  if (pieces == 1 || cv::getNumThreads() <= 1) {
    body(0, n);
    return;
  }
  cv::parallel_for_(
      cv::Range(0, pieces),
      [&](const cv::Range& r) {
        body(static_cast<int>(static_cast<int64_t>(r.start) * n / pieces),
             static_cast<int>(static_cast<int64_t>(r.end) * n / pieces));
      },
      pieces);
}

int Reflect101(int p, int n) {
  if (n == 1) return 0;
  while (p < 0 || p >= n) p = p < 0 ? -p : 2 * n - 2 - p;
  return p;
}

// cv::GaussianBlur(src, dst, Size(), sigma, sigma) for CV_32F: ksize = round(8 sigma + 1) | 1,
// BORDER_REFLECT_101; separable, columns first.
void GaussianBlur(const cv::Mat& src, cv::Mat& dst, double sigma) {
  const int ksize = static_cast<int>(std::lrint(sigma * 8 + 1)) | 1;
  const int half = ksize / 2;
  std::vector<double> kd(half + 1);
  double sum = 0;
  for (int i = 0; i < ksize; ++i) {
    const double x = i - half;
    const double t = std::exp(-0.5 / (sigma * sigma) * x * x);
    sum += t;
    if (i >= half) kd[i - half] = t;
  }
  std::vector<float> kf(half + 1);
  for (int i = 0; i <= half; ++i) kf[i] = static_cast<float>(kd[i] / sum);
  const float* k = kf.data();
  const int rows = src.rows, cols = src.cols;
  dst.create(rows, cols, CV_32F);
  // Row by row, the column pass into a padded row and the row pass from it: the rows a column
  // pass reads stay in cache from the row before, and nothing image-sized is written twice.
  ParallelFor(rows, 32, [&](int y0, int y1) {
    Workspace& ws = ThreadWorkspace();  // this thread's scratch rows
    ws.up.resize(half);
    ws.down.resize(half);
    ws.pad.resize(cols + 2 * half);
    float* p = ws.pad.data() + half;
    for (int y = y0; y < y1; ++y) {
      for (int i = 1; i <= half; ++i) {
        ws.up[i - 1] = src.ptr<float>(Reflect101(y - i, rows));
        ws.down[i - 1] = src.ptr<float>(Reflect101(y + i, rows));
      }
      kern::BlurColumns(ws.up.data(), ws.down.data(), src.ptr<float>(y), k, half, cols, p);
      for (int i = 1; i <= half; ++i) {
        p[-i] = p[Reflect101(-i, cols)];
        p[cols - 1 + i] = p[Reflect101(cols - 1 + i, cols)];
      }
      kern::BlurRow(p, k, half, cols, dst.ptr<float>(y));
    }
  });
}

// cv::resize(src, dst, 2x, INTER_LINEAR) for CV_32F: each output pixel from the input at
// (x + 0.5) / 2 - 0.5, clamped at the edges.
void Upsample2x(const cv::Mat& src, cv::Mat& dst, Workspace& ws) {
  const int rows = src.rows, cols = src.cols;
  cv::Mat& wide = ws.tmp;  // rows x 2 cols
  wide.create(rows, 2 * cols, CV_32F);
  for (int y = 0; y < rows; ++y) {
    const float* s = src.ptr<float>(y);
    float* o = wide.ptr<float>(y);
    for (int x = 0; x < cols; ++x) {
      const float l = s[x > 0 ? x - 1 : 0], c = s[x], r = s[x + 1 < cols ? x + 1 : cols - 1];
      o[2 * x] = x > 0 ? 0.25f * l + 0.75f * c : c;
      o[2 * x + 1] = x + 1 < cols ? 0.75f * c + 0.25f * r : c;
    }
  }
  dst.create(2 * rows, 2 * cols, CV_32F);
  for (int y = 0; y < rows; ++y) {
    const float* u = wide.ptr<float>(y > 0 ? y - 1 : 0);
    const float* c = wide.ptr<float>(y);
    const float* d = wide.ptr<float>(y + 1 < rows ? y + 1 : rows - 1);
    float* o0 = dst.ptr<float>(2 * y);
    float* o1 = dst.ptr<float>(2 * y + 1);
    const bool top = y == 0, bottom = y + 1 == rows;
    for (int x = 0; x < 2 * cols; ++x) {
      o0[x] = top ? c[x] : 0.25f * u[x] + 0.75f * c[x];
      o1[x] = bottom ? c[x] : 0.75f * c[x] + 0.25f * d[x];
    }
  }
}

// cv::resize(src, dst, half size, INTER_NEAREST): every second pixel.
void Decimate(const cv::Mat& src, cv::Mat& dst) {
  dst.create(src.rows / 2, src.cols / 2, CV_32F);
  for (int y = 0; y < dst.rows; ++y) {
    const float* s = src.ptr<float>(2 * y);
    float* o = dst.ptr<float>(y);
    for (int x = 0; x < dst.cols; ++x) o[x] = s[2 * x];
  }
}

// A refined extremum: where it is in the pyramid, and the keypoint cv::SIFT reports for it
// (before the first octave's rescaling).
struct Candidate {
  int octave = 0, layer = 0, r = 0, c = 0;
  float x = 0, y = 0, size = 0, response = 0;  // in the base image's pixels
  int packed_octave = 0;
};

// The DoG's value and its first and second derivatives at (layer, r, c) of an octave, by
// central differences, in the units adjustLocalExtrema uses (the image scaled to 0..1).
struct Derivatives {
  float value, dx, dy, ds, dxx, dyy, dss, dxy, dxs, dys;
};

Derivatives DerivativesAt(const std::vector<cv::Mat>& dog, int octave, int layer, int r, int c) {
  constexpr float kImgScale = 1.0f / 255;
  constexpr float kDeriv = kImgScale * 0.5f;
  constexpr float kDeriv2 = kImgScale;
  constexpr float kCross = kImgScale * 0.25f;
  const int idx = octave * (kLayers + 2) + layer;
  const cv::Mat &img = dog[idx], &prev = dog[idx - 1], &next = dog[idx + 1];
  const auto at = [](const cv::Mat& m, int y, int x) { return m.ptr<float>(y)[x]; };
  Derivatives d;
  d.value = at(img, r, c);
  d.dx = (at(img, r, c + 1) - at(img, r, c - 1)) * kDeriv;
  d.dy = (at(img, r + 1, c) - at(img, r - 1, c)) * kDeriv;
  d.ds = (at(next, r, c) - at(prev, r, c)) * kDeriv;
  const float v2 = d.value * 2;
  d.dxx = (at(img, r, c + 1) + at(img, r, c - 1) - v2) * kDeriv2;
  d.dyy = (at(img, r + 1, c) + at(img, r - 1, c) - v2) * kDeriv2;
  d.dss = (at(next, r, c) + at(prev, r, c) - v2) * kDeriv2;
  d.dxy = (at(img, r + 1, c + 1) - at(img, r + 1, c - 1) - at(img, r - 1, c + 1) +
           at(img, r - 1, c - 1)) *
          kCross;
  d.dxs =
      (at(next, r, c + 1) - at(next, r, c - 1) - at(prev, r, c + 1) + at(prev, r, c - 1)) * kCross;
  d.dys =
      (at(next, r + 1, c) - at(next, r - 1, c) - at(prev, r + 1, c) + at(prev, r - 1, c)) * kCross;
  return d;
}

// OpenCV's adjustLocalExtrema: false when the extremum moves out, does not converge, is weak
// or lies on an edge.
bool Refine(const std::vector<cv::Mat>& dog, int octave, int layer, int r, int c,
            const SiftOptions& o, Candidate* out) {
  const float contrast = static_cast<float>(o.contrast_threshold);
  const float edge = static_cast<float>(o.edge_threshold);
  float xi = 0, xr = 0, xc = 0;
  int step = 0;
  for (; step < kMaxInterpSteps; ++step) {
    const Derivatives d = DerivativesAt(dog, octave, layer, r, c);
    // H X = dD by Cramer's rule (cv::Matx33f::solve with DECOMP_LU); a singular H gives X = 0.
    const float a00 = d.dxx, a01 = d.dxy, a02 = d.dxs, a10 = d.dxy, a11 = d.dyy, a12 = d.dys,
                a20 = d.dxs, a21 = d.dys, a22 = d.dss;
    const float det = a00 * (a11 * a22 - a21 * a12) - a01 * (a10 * a22 - a20 * a12) +
                      a02 * (a10 * a21 - a20 * a11);
    float X[3] = {0, 0, 0};
    if (det != 0) {
      const float id = 1 / det;
      const float b0 = d.dx, b1 = d.dy, b2 = d.ds;
      X[0] = id * (b0 * (a11 * a22 - a12 * a21) - a01 * (b1 * a22 - a12 * b2) +
                   a02 * (b1 * a21 - a11 * b2));
      X[1] = id * (a00 * (b1 * a22 - a12 * b2) - b0 * (a10 * a22 - a12 * a20) +
                   a02 * (a10 * b2 - b1 * a20));
      X[2] = id * (a00 * (a11 * b2 - b1 * a21) - a01 * (a10 * b2 - b1 * a20) +
                   b0 * (a10 * a21 - a11 * a20));
    }
    xi = -X[2];
    xr = -X[1];
    xc = -X[0];
    if (std::fabs(xi) < 0.5f && std::fabs(xr) < 0.5f && std::fabs(xc) < 0.5f) break;
    constexpr float kFar = static_cast<float>(INT32_MAX / 3);
    if (std::fabs(xi) > kFar || std::fabs(xr) > kFar || std::fabs(xc) > kFar) return false;
    c += static_cast<int>(std::lrint(xc));
    r += static_cast<int>(std::lrint(xr));
    layer += static_cast<int>(std::lrint(xi));
    const cv::Mat& img = dog[octave * (kLayers + 2) + 1];
    if (layer < 1 || layer > kLayers || c < kBorder || c >= img.cols - kBorder || r < kBorder ||
        r >= img.rows - kBorder) {
      return false;
    }
  }
  if (step >= kMaxInterpSteps) return false;
  const Derivatives d = DerivativesAt(dog, octave, layer, r, c);
  const float t = d.dx * xc + d.dy * xr + d.ds * xi;
  const float contr = d.value * (1.0f / 255) + t * 0.5f;
  if (std::fabs(contr) * kLayers < contrast) return false;
  const float tr = d.dxx + d.dyy;
  const float det = d.dxx * d.dyy - d.dxy * d.dxy;
  if (det <= 0 || tr * tr * edge >= (edge + 1) * (edge + 1) * det) return false;
  out->octave = octave;
  out->layer = layer;
  out->r = r;
  out->c = c;
  out->x = (static_cast<float>(c) + xc) * static_cast<float>(1 << octave);
  out->y = (static_cast<float>(r) + xr) * static_cast<float>(1 << octave);
  out->packed_octave =
      octave + (layer << 8) + (static_cast<int>(std::lrint((xi + 0.5) * 255)) << 16);
  out->size = static_cast<float>(o.sigma) *
              std::pow(2.0f, (static_cast<float>(layer) + xi) / kLayers) *
              static_cast<float>(1 << octave) * 2;
  out->response = std::fabs(contr);
  return true;
}

// OpenCV's calcOrientationHist: the smoothed 36-bin histogram of gradient orientations around
// (r, c), Gaussian-weighted; returns its maximum.
float OrientationHistogram(const cv::Mat& img, int r, int c, int radius, float sigma, float* hist,
                           Workspace& ws) {
  const float expf_scale = -1.0f / (2.0f * sigma * sigma);
  const size_t len = static_cast<size_t>(2 * radius + 1) * (2 * radius + 1);
  ws.dx.resize(len);
  ws.dy.resize(len);
  ws.w.resize(len);
  ws.ori.resize(len);
  ws.mag.resize(len);
  int k = 0;
  const int j0 = std::max(-radius, 1 - c), j1 = std::min(radius, img.cols - 2 - c);
  for (int i = -radius; i <= radius && j0 <= j1; ++i) {
    const int y = r + i;
    if (y <= 0 || y >= img.rows - 1) continue;
    kern::OrientationRow(img.ptr<float>(y), img.ptr<float>(y - 1), img.ptr<float>(y + 1), c + j0,
                         j0, j1 - j0 + 1, i, expf_scale, ws.dx.data() + k, ws.dy.data() + k,
                         ws.w.data() + k);
    k += j1 - j0 + 1;
  }
  kern::Gradients(ws.dx.data(), ws.dy.data(), ws.w.data(), k, ws.ori.data(), ws.mag.data());
  float raw[kOriBins + 4] = {};
  float* temp = raw + 2;
  for (int j = 0; j < k; ++j) {
    int bin = static_cast<int>(std::lrint(kOriBins / 360.0f * ws.ori[j]));
    if (bin >= kOriBins) bin -= kOriBins;
    if (bin < 0) bin += kOriBins;
    temp[bin] += ws.mag[j];
  }
  temp[-1] = temp[kOriBins - 1];
  temp[-2] = temp[kOriBins - 2];
  temp[kOriBins] = temp[0];
  temp[kOriBins + 1] = temp[1];
  float maxval = 0;
  for (int i = 0; i < kOriBins; ++i) {
    hist[i] = (temp[i - 2] + temp[i + 2]) * (1.0f / 16) +
              (temp[i - 1] + temp[i + 1]) * (4.0f / 16) + temp[i] * (6.0f / 16);
    maxval = i == 0 ? hist[0] : std::max(maxval, hist[i]);
  }
  return maxval;
}

// OpenCV's calcSIFTDescriptor: 4x4 cells x 8 orientations around `pt` at `ori` degrees and
// scale `scl`, trilinear votes, clipped at 0.2, scaled to 512, rounded to 0..255.
void Descriptor(const cv::Mat& img, float ptx, float pty, float ori, float scl, float* dst,
                Workspace& ws) {
  constexpr int d = kDescWidth, n = kDescBins;
  const int px = static_cast<int>(std::lrint(ptx)), py = static_cast<int>(std::lrint(pty));
  float cos_t = std::cos(ori * static_cast<float>(CV_PI / 180));
  float sin_t = std::sin(ori * static_cast<float>(CV_PI / 180));
  const float bins_per_rad = n / 360.0f;
  const float exp_scale = -1.0f / (d * d * 0.5f);
  const float hist_width = kDescSclFactor * scl;
  int radius = static_cast<int>(std::lrint(hist_width * 1.4142135623730951f * (d + 1) * 0.5f));
  radius = std::min(radius, static_cast<int>(std::sqrt(static_cast<double>(img.cols) * img.cols +
                                                       static_cast<double>(img.rows) * img.rows)));
  cos_t /= hist_width;
  sin_t /= hist_width;
  const size_t len = static_cast<size_t>(2 * radius + 1) * (2 * radius + 1);
  for (auto* v : {&ws.dx, &ws.dy, &ws.w, &ws.rbin, &ws.cbin, &ws.ori, &ws.mag, &ws.valid}) {
    v->resize(len);
  }
  ws.idx.resize(len);
  ws.votes.resize(8 * len);
  const int rows = img.rows, cols = img.cols;
  // The columns j of row i where lo < a j + b < hi, widened by one (the exact test follows).
  const auto narrow = [radius](float a, float b, float lo, float hi, int* j0, int* j1) {
    if (std::fabs(a) < 1e-6f) {
      if (!(b > lo - 1e-3f && b < hi + 1e-3f)) *j1 = *j0 - 1;  // none
      return;
    }
    float e0 = (lo - b) / a, e1 = (hi - b) / a;
    if (e0 > e1) std::swap(e0, e1);
    *j0 =
        std::max(*j0, static_cast<int>(std::max(std::floor(e0), -static_cast<float>(radius))) - 1);
    *j1 = std::min(*j1, static_cast<int>(std::min(std::ceil(e1), static_cast<float>(radius))) + 1);
  };
  int k = 0;
  for (int i = -radius; i <= radius; ++i) {
    const int r = py + i;
    if (r <= 0 || r >= rows - 1) continue;
    const float fi = static_cast<float>(i);
    int j0 = std::max(-radius, 1 - px), j1 = std::min(radius, cols - 2 - px);
    narrow(sin_t, fi * cos_t + kern::kGridHalf - 0.5f, -1, d, &j0, &j1);   // rbin
    narrow(cos_t, -fi * sin_t + kern::kGridHalf - 0.5f, -1, d, &j0, &j1);  // cbin
    if (j1 < j0) continue;
    kern::DescriptorRow(img.ptr<float>(r), img.ptr<float>(r - 1), img.ptr<float>(r + 1), px, j0,
                        j1 - j0 + 1, fi, cos_t, sin_t, exp_scale, ws.dx.data() + k,
                        ws.dy.data() + k, ws.rbin.data() + k, ws.cbin.data() + k, ws.w.data() + k,
                        ws.valid.data() + k);
    k += j1 - j0 + 1;
  }
  kern::Gradients(ws.dx.data(), ws.dy.data(), ws.w.data(), k, ws.ori.data(), ws.mag.data());
  kern::DescriptorVotes(ws.rbin.data(), ws.cbin.data(), ws.ori.data(), ws.mag.data(),
                        ws.valid.data(), k, ori, bins_per_rad, ws.idx.data(), ws.votes.data(),
                        ws.votes.data() + len, ws.votes.data() + 2 * len, ws.votes.data() + 3 * len,
                        ws.votes.data() + 4 * len, ws.votes.data() + 5 * len,
                        ws.votes.data() + 6 * len, ws.votes.data() + 7 * len);
  constexpr int kHistLen = (d + 2) * (d + 2) * (n + 2);
  // Two histograms, even and odd samples, summed at the end: neighbouring samples mostly vote
  // into the same bins, and one histogram would make each add wait for the one before.
  float hist[kHistLen] = {}, odd[kHistLen] = {};
  const float* vote = ws.votes.data();
  const auto add = [&](float* h, int j) {
    // Samples outside the window vote 0, which changes nothing.
    const int idx = ws.idx[j];
    h[idx] += vote[j];
    h[idx + 1] += vote[len + j];
    h[idx + (n + 2)] += vote[2 * len + j];
    h[idx + (n + 3)] += vote[3 * len + j];
    h[idx + (d + 2) * (n + 2)] += vote[4 * len + j];
    h[idx + (d + 2) * (n + 2) + 1] += vote[5 * len + j];
    h[idx + (d + 3) * (n + 2)] += vote[6 * len + j];
    h[idx + (d + 3) * (n + 2) + 1] += vote[7 * len + j];
  };
  int sample = 0;
  for (; sample + 1 < k; sample += 2) {
    add(hist, sample);
    add(odd, sample + 1);
  }
  if (sample < k) add(hist, sample);
  for (int b = 0; b < kHistLen; ++b) hist[b] += odd[b];
  for (int i = 0; i < d; ++i) {
    for (int j = 0; j < d; ++j) {
      const int idx = ((i + 1) * (d + 2) + (j + 1)) * (n + 2);
      hist[idx] += hist[idx + n];
      hist[idx + 1] += hist[idx + n + 1];
      for (int b = 0; b < n; ++b) dst[(i * d + j) * n + b] = hist[idx + b];
    }
  }
  constexpr int kLen = d * d * n;
  float nrm2 = 0;
  for (int b = 0; b < kLen; ++b) nrm2 += dst[b] * dst[b];
  const float thr = std::sqrt(nrm2) * kDescMagThr;
  nrm2 = 0;
  for (int b = 0; b < kLen; ++b) {
    const float v = std::min(dst[b], thr);
    dst[b] = v;
    nrm2 += v * v;
  }
  const float scale = kDescIntFactor / std::max(std::sqrt(nrm2), FLT_EPSILON);
  for (int b = 0; b < kLen; ++b)
    dst[b] = static_cast<float>(cv::saturate_cast<uint8_t>(dst[b] * scale));
}

bool Stronger(float ra, float ya, float xa, float rb, float yb, float xb) {
  if (ra != rb) return ra > rb;
  if (ya != yb) return ya < yb;
  return xa < xb;
}

}  // namespace

absl::Status DetectAndComputeSift(const cv::Mat& gray, const SiftOptions& o,
                                  std::vector<cv::KeyPoint>* keypoints, cv::Mat* descriptors) {
  if (gray.empty() || gray.type() != CV_8UC1) {
    return absl::InvalidArgumentError(
        absl::StrCat("SIFT needs a non-empty 8-bit grayscale image, got type ", gray.type(), " of ",
                     gray.cols, "x", gray.rows));
  }
  Workspace& ws = ThreadWorkspace();
  keypoints->clear();
  const int first_octave = o.upsample ? -1 : 0;
  const float sigma = static_cast<float>(o.sigma);

  // The base image: the input as floats (0..255), doubled when asked, blurred to sigma.
  gray.convertTo(ws.input, CV_32F);
  if (o.upsample) Upsample2x(ws.input, ws.base, ws);
  const cv::Mat& base = o.upsample ? ws.base : ws.input;
  const float assumed = o.upsample ? kInitSigma * 2 : kInitSigma;
  const double sig_diff = std::sqrt(std::max(sigma * sigma - assumed * assumed, 0.01f));
  int octaves =
      static_cast<int>(std::lrint(
          std::log(static_cast<double>(std::min(base.cols, base.rows))) / std::log(2.) - 2)) -
      first_octave;
  while (octaves > 1 && std::min(base.cols, base.rows) >> (octaves - 1) < 1) --octaves;
  octaves = std::max(octaves, 1);
  ws.gauss.resize(static_cast<size_t>(octaves) * (kLayers + 3));
  ws.dog.resize(static_cast<size_t>(octaves) * (kLayers + 2));
  GaussianBlur(base, ws.gauss[0], sig_diff);

  // The Gaussian pyramid: each scale from the previous one; an octave starts from the previous
  // octave's scale 2 sigma, decimated.
  double sig[kLayers + 3];
  sig[0] = sigma;
  const double k = std::pow(2., 1. / kLayers);
  for (int i = 1; i < kLayers + 3; ++i) {
    const double prev = std::pow(k, static_cast<double>(i - 1)) * sigma;
    const double total = prev * k;
    sig[i] = std::sqrt(total * total - prev * prev);
  }
  for (int oc = 0; oc < octaves; ++oc) {
    for (int i = 0; i < kLayers + 3; ++i) {
      cv::Mat& dst = ws.gauss[oc * (kLayers + 3) + i];
      if (oc == 0 && i == 0) continue;
      if (i == 0) {
        Decimate(ws.gauss[(oc - 1) * (kLayers + 3) + kLayers], dst);
      } else {
        GaussianBlur(ws.gauss[oc * (kLayers + 3) + i - 1], dst, sig[i]);
      }
    }
    for (int i = 0; i < kLayers + 2; ++i) {
      const cv::Mat& a = ws.gauss[oc * (kLayers + 3) + i + 1];
      const cv::Mat& b = ws.gauss[oc * (kLayers + 3) + i];
      cv::Mat& dst = ws.dog[oc * (kLayers + 2) + i];
      dst.create(a.rows, a.cols, CV_32F);
      ParallelFor(a.rows, 64, [&](int y0, int y1) {
        for (int y = y0; y < y1; ++y) {
          kern::Subtract(a.ptr<float>(y), b.ptr<float>(y), a.cols, dst.ptr<float>(y));
        }
      });
    }
  }

  // Extrema of the DoG, refined.
  const float threshold =
      std::floor(static_cast<float>(0.5 * o.contrast_threshold / kLayers * 255));
  std::vector<Candidate> cands;
  constexpr int kRowsAPiece = 16;
  std::vector<std::vector<Candidate>> found;  // per piece of rows, merged in order
  for (int oc = 0; oc < octaves; ++oc) {
    for (int i = 1; i <= kLayers; ++i) {
      const int idx = oc * (kLayers + 2) + i;
      const cv::Mat &img = ws.dog[idx], &prev = ws.dog[idx - 1], &next = ws.dog[idx + 1];
      if (img.rows <= 2 * kBorder || img.cols <= 2 * kBorder) continue;
      const int scan_rows = img.rows - 2 * kBorder;
      const int pieces = (scan_rows + kRowsAPiece - 1) / kRowsAPiece;
      found.assign(pieces, {});
      ParallelFor(pieces, 1, [&](int p0, int p1) {
        Workspace& s = ThreadWorkspace();
        s.flags.assign(img.cols, 0);
        s.colmax.resize(img.cols);
        s.colmin.resize(img.cols);
        for (int piece = p0; piece < p1; ++piece) {
          const int r0 = kBorder + piece * kRowsAPiece;
          const int r1 = std::min(img.rows - kBorder, r0 + kRowsAPiece);
          for (int r = r0; r < r1; ++r) {
            const float* rows[9] = {
                prev.ptr<float>(r - 1), prev.ptr<float>(r), prev.ptr<float>(r + 1),
                img.ptr<float>(r - 1),  img.ptr<float>(r),  img.ptr<float>(r + 1),
                next.ptr<float>(r - 1), next.ptr<float>(r), next.ptr<float>(r + 1)};
            kern::ExtremaRow(rows, kBorder, img.cols - kBorder, threshold, s.colmax.data(),
                             s.colmin.data(), s.flags.data());
            for (int c = kBorder; c < img.cols - kBorder; ++c) {
              if (c + 8 <= img.cols - kBorder) {  // most of a row is not an extremum
                uint64_t eight;
                std::memcpy(&eight, s.flags.data() + c, sizeof(eight));
                if (eight == 0) {
                  c += 7;
                  continue;
                }
              }
              if (!s.flags[c]) continue;
              Candidate cand;
              if (Refine(ws.dog, oc, i, r, c, o, &cand)) found[piece].push_back(cand);
            }
          }
        }
      });
      for (const std::vector<Candidate>& f : found) cands.insert(cands.end(), f.begin(), f.end());
    }
  }
  // The same extremum reached from two starting points, once (KeyPointsFilter::
  // removeDuplicatedSorted).
  std::sort(cands.begin(), cands.end(), [](const Candidate& a, const Candidate& b) {
    if (a.x != b.x) return a.x < b.x;
    if (a.y != b.y) return a.y < b.y;
    return a.size < b.size;
  });
  cands.erase(std::unique(cands.begin(), cands.end(),
                          [](const Candidate& a, const Candidate& b) {
                            return a.x == b.x && a.y == b.y && a.size == b.size;
                          }),
              cands.end());
  std::stable_sort(cands.begin(), cands.end(), [](const Candidate& a, const Candidate& b) {
    return Stronger(a.response, a.y, a.x, b.response, b.y, b.x);
  });
  if (o.max_keypoints > 0 && static_cast<int>(cands.size()) > o.max_keypoints) {
    cands.resize(o.max_keypoints);  // their orientations are the strongest keypoints
  }

  // Orientations: one keypoint per histogram peak.
  struct Oriented {
    const Candidate* cand;
    float angle;
  };
  std::vector<float> angles(cands.size() * kOriBins);  // at most one a bin
  std::vector<int> num_angles(cands.size(), 0);
  ParallelFor(static_cast<int>(cands.size()), 16, [&](int c0, int c1) {
    Workspace& s = ThreadWorkspace();
    float hist[kOriBins];
    for (int ci = c0; ci < c1; ++ci) {
      const Candidate& cand = cands[ci];
      const float scl_octv = cand.size * 0.5f / static_cast<float>(1 << cand.octave);
      const float omax = OrientationHistogram(
          ws.gauss[cand.octave * (kLayers + 3) + cand.layer], cand.r, cand.c,
          static_cast<int>(std::lrint(kOriRadius * scl_octv)), kOriSigmaFactor * scl_octv, hist, s);
      const float mag_thr = omax * kOriPeakRatio;
      for (int j = 0; j < kOriBins; ++j) {
        const int l = j > 0 ? j - 1 : kOriBins - 1;
        const int r2 = j < kOriBins - 1 ? j + 1 : 0;
        if (hist[j] > hist[l] && hist[j] > hist[r2] && hist[j] >= mag_thr) {
          float bin = static_cast<float>(j) +
                      0.5f * (hist[l] - hist[r2]) / (hist[l] - 2 * hist[j] + hist[r2]);
          bin = bin < 0 ? kOriBins + bin : bin >= kOriBins ? bin - kOriBins : bin;
          float angle = 360.0f - (360.0f / kOriBins) * bin;
          if (std::fabs(angle - 360.0f) < FLT_EPSILON) angle = 0;
          angles[static_cast<size_t>(ci) * kOriBins + num_angles[ci]++] = angle;
        }
      }
    }
  });
  std::vector<Oriented> oriented;
  oriented.reserve(cands.size() + cands.size() / 4);
  for (size_t ci = 0; ci < cands.size(); ++ci) {
    for (int a = 0; a < num_angles[ci]; ++a)
      oriented.push_back({&cands[ci], angles[ci * kOriBins + a]});
  }
  if (o.max_keypoints > 0 && static_cast<int>(oriented.size()) > o.max_keypoints) {
    oriented.resize(o.max_keypoints);
  }

  // Descriptors, and the keypoints in the input's pixels.
  const float to_input = o.upsample ? 0.5f : 1.0f;
  descriptors->create(static_cast<int>(oriented.size()), kDescWidth * kDescWidth * kDescBins,
                      CV_32F);
  keypoints->reserve(oriented.size());
  ParallelFor(static_cast<int>(oriented.size()), 16, [&](int k0, int k1) {
    Workspace& s = ThreadWorkspace();
    for (int i = k0; i < k1; ++i) {
      const Candidate& cand = *oriented[i].cand;
      const float octave_scale = 1.0f / static_cast<float>(1 << cand.octave);
      float angle = 360.0f - oriented[i].angle;
      if (std::fabs(angle - 360.0f) < FLT_EPSILON) angle = 0;
      Descriptor(ws.gauss[cand.octave * (kLayers + 3) + cand.layer], cand.x * octave_scale,
                 cand.y * octave_scale, angle, cand.size * octave_scale * 0.5f,
                 descriptors->ptr<float>(i), s);
    }
  });
  for (size_t i = 0; i < oriented.size(); ++i) {
    const Candidate& cand = *oriented[i].cand;
    cv::KeyPoint kp(cand.x * to_input, cand.y * to_input, cand.size * to_input, oriented[i].angle,
                    cand.response);
    kp.octave = o.upsample
                    ? (cand.packed_octave & ~255) | ((cand.packed_octave + first_octave) & 255)
                    : cand.packed_octave;
    keypoints->push_back(kp);
  }
  return absl::OkStatus();
}

const char* SiftKernelTarget() {
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
  if (__builtin_cpu_supports("avx512f")) return "avx512f";
  if (__builtin_cpu_supports("avx2")) return "avx2";
#endif
  return "default";
}

}  // namespace odu::core::internal
