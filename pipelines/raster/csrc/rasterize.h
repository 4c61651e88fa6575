// Native CPU 3DGS rasterizer: the constants, SIMD and maths helpers every stage shares, and the stages'
// entry points (projection.cpp, forward.cpp, backward.cpp; bindings.cpp exposes them to Python).
//
// The maths is the one written out in pipelines/raster/torch_ref.py (the plain-torch twin this file is
// tested against); the constants below must stay equal to the ones there.
//
// Layout of the work:
//   project()            per Gaussian (OpenMP, static): mean2d, conic, depth, radius, tile rect, row extent
//   rasterize_forward()  binning (radix sort by depth, then a stable counting sort by tile), then one
//                        tile per task (OpenMP, schedule(dynamic)); inside a tile the Gaussians are walked
//                        front to back; each touches only the 8-pixel chunks of its tile that can reach
//                        alpha >= 1/255: per pixel row the chord of the ellipse d^T conic d <= 2 ln(255 o)
//                        (row_chord, a conservative bound; every touched pixel is still tested), one
//                        unaligned chunk where the chord is at most 8 px wide. An entry's chunks are
//                        listed first (collect_chunks) and then run two at a time, 8 pixels per SIMD
//                        operation (GCC vector extensions; native.py records the evidence); exp is an
//                        inlined polynomial because libm's expf does not vectorise without -ffast-math,
//                        which we do not use (it would break the NaN/inf checks).
//   rasterize_backward() the reverse walk of the 3DGS paper: T is recovered by dividing by (1 - alpha),
//                        suffix sums carry colour and depth; it walks the chunk lists the forward kept
//                        (chunk_start / chunk_list: no row chords recomputed), lane
//                        accumulators per entry, reduced once per entry (lane_sums8, a fixed order);
//                        each (tile, Gaussian) entry writes its own gradient slot (every slot exactly
//                        once, no zero fill of the buffer), slots are summed per Gaussian afterwards in
//                        rank order, so no atomics and the same bits for any thread count.
//   project_backward()   conic -> cov2d -> (J, cov_cam) -> cov3d -> quats / scales, mean2d / z -> means.
//
// Denormals: exp's argument is clamped to [-12, 0] (exp(-12) < 1/255, so clamped pixels are skipped
// anyway) and each parallel region sets flush-to-zero / denormals-are-zero, restoring MXCSR afterwards.
// Compiled with -ffp-contract=off so that the forward and the backward recompute bit-identical alphas
// (the backward decides again which pixels a Gaussian touched) and so that results match the twin's
// float32 evaluation order.

#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/from_blob.h>
#include <ATen/ops/full.h>
#include <ATen/ops/zeros.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <mutex>
#include <vector>

#include <omp.h>

#if defined(__SSE__) || defined(__x86_64__)
#include <immintrin.h>
#define SR_HAVE_MXCSR 1
#endif

namespace sr {

constexpr float kEps2d = 0.3f;
constexpr float kFovMargin = 0.3f;
constexpr float kAlphaMin = 1.0f / 255.0f;
constexpr float kAlphaMax = 0.99f;
constexpr float kTransMin = 1e-4f;
constexpr float kQuatEps = 1e-12f;
constexpr float kPowerFloor = -12.0f;
constexpr float kRowPad = 1.0f;  // px of slack on the row range, far above float rounding
constexpr float kColPad = 0.5f;  // px of slack on a row's chord of the alpha >= 1/255 ellipse
constexpr float kChordSlack = 1e-3f;  // relative (and absolute) slack on that ellipse's bound k
constexpr int kSlotBase = 7;
// Per-Gaussian loops (projection and its backward, entry lists, slot sums) take 0.03-0.1 us per item;
// an OpenMP region costs a few us on an idle machine, so they run in parallel from this size on.
// (Measured at 20k Gaussians on 2 idle cores: the parallel projection and projection backward save
// about 1.5 ms per forward+backward.) On a machine whose other cores are busy a region can stall for a
// scheduler slice waiting for its second thread; callers there should set fewer threads.
constexpr int64_t kMinParallelItems = 4096;

// Sets FTZ/DAZ for the lifetime of the object in the calling thread.
struct FlushDenormals {
#ifdef SR_HAVE_MXCSR
  unsigned int saved;
  FlushDenormals() : saved(_mm_getcsr()) { _mm_setcsr(saved | 0x8040u); }
  ~FlushDenormals() { _mm_setcsr(saved); }
#endif
};

struct Cam {
  float R[9];
  float t[3];
  float fx, fy, cx, cy;
  int width, height;
  float near_plane, far_plane;
  float lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg;
};

inline Cam make_cam(const at::Tensor& viewmat, double fx, double fy, double cx, double cy, int64_t width,
             int64_t height, double near_plane, double far_plane) {
  TORCH_CHECK(viewmat.sizes() == at::IntArrayRef({4, 4}), "viewmat must be [4, 4]");
  auto vm = viewmat.to(at::kCPU, at::kDouble).contiguous();
  const double* v = vm.data_ptr<double>();
  Cam c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[3 * i + j] = static_cast<float>(v[4 * i + j]);
    c.t[i] = static_cast<float>(v[4 * i + 3]);
  }
  c.fx = static_cast<float>(fx);
  c.fy = static_cast<float>(fy);
  c.cx = static_cast<float>(cx);
  c.cy = static_cast<float>(cy);
  c.width = static_cast<int>(width);
  c.height = static_cast<int>(height);
  c.near_plane = static_cast<float>(near_plane);
  c.far_plane = static_cast<float>(far_plane);
  const double tan_x = 0.5 * width / fx, tan_y = 0.5 * height / fy;
  c.lim_x_pos = static_cast<float>((width - cx) / fx + kFovMargin * tan_x);
  c.lim_x_neg = static_cast<float>(cx / fx + kFovMargin * tan_x);
  c.lim_y_pos = static_cast<float>((height - cy) / fy + kFovMargin * tan_y);
  c.lim_y_neg = static_cast<float>(cy / fy + kFovMargin * tan_y);
  return c;
}

// exp(x) for x in [kPowerFloor, 0]: Cody-Waite reduction by ln 2 and a degree-6 polynomial
// (Cephes coefficients), about 1 ulp; pure arithmetic so the pixel loops vectorise.
inline float exp_nonpositive(float x) {
  const float t = x * 1.44269504088896341f;
  const float n = (t + 12582912.0f) - 12582912.0f;  // round to nearest integer
  const float r = (x - n * 0.693359375f) + n * 2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &bits, sizeof(scale));
  return p * scale;
}

// Explicit 8-lane SIMD with GCC vector extensions (AVX2 registers under -march=x86-64-v3, pairs of SSE
// registers under x86-64-v2). Tile rows are processed 8 pixels at a time; this replaced `omp simd`
// loops that GCC reported as vectorised but then entered through a scalar alignment peel.
constexpr int kLanes = 8;
typedef float vf8 __attribute__((vector_size(32)));
typedef int32_t vi8 __attribute__((vector_size(32)));
const vf8 kLaneIndex = {0.0f, 1.0f, 2.0f, 3.0f, 4.0f, 5.0f, 6.0f, 7.0f};

inline vf8 splat(float x) { return vf8{x, x, x, x, x, x, x, x}; }
inline vi8 splat_i(int32_t x) { return vi8{x, x, x, x, x, x, x, x}; }
inline vf8 vload(const float* p) { vf8 v; std::memcpy(&v, p, sizeof(v)); return v; }
inline vi8 vload_i(const int32_t* p) { vi8 v; std::memcpy(&v, p, sizeof(v)); return v; }
inline void vstore(float* p, vf8 v) { std::memcpy(p, &v, sizeof(v)); }
inline void vstore_i(int32_t* p, vi8 v) { std::memcpy(p, &v, sizeof(v)); }
// same operand order and NaN behaviour as std::min / std::max
inline vf8 vmin(vf8 a, vf8 b) { return b < a ? b : a; }
inline vf8 vmax(vf8 a, vf8 b) { return a < b ? b : a; }
// number of true lanes of a comparison mask (lanes are -1 or 0)
inline int count_true(vi8 m) {
#if defined(__AVX__)
  return __builtin_popcount(_mm256_movemask_ps(reinterpret_cast<__m256>(m)));
#else
  int s = 0;
  for (int i = 0; i < kLanes; ++i) s -= m[i];
  return s;
#endif
}

// Lane-wise exp_nonpositive, the same operations in the same order.
inline vf8 exp_nonpositive(vf8 x) {
  const vf8 t = x * 1.44269504088896341f;
  const vf8 n = (t + 12582912.0f) - 12582912.0f;
  const vf8 r = (x - n * 0.693359375f) + n * 2.12194440e-4f;
  vf8 p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const vi8 bits = (__builtin_convertvector(n, vi8) + 127) << 23;
  return p * reinterpret_cast<const vf8&>(bits);
}

// float -> int clamped to [lo, hi] before the conversion (which would be undefined out of range or for NaN)
inline int clamp_to_int(float v, int lo, int hi) {
  if (!(v > static_cast<float>(lo))) return lo;
  if (!(v < static_cast<float>(hi))) return hi;
  return static_cast<int>(v);
}

// The tile-relative columns lo..hi of one pixel row that can reach alpha >= 1/255, i.e. the row's chord of
// the ellipse d^T conic d <= kq (kq: 2 ln(255 opacity) plus kChordSlack, see project()), widened by
// kColPad px and cut to the bounding columns blo..bhi. mx_rel = mean2d.x - 0.5 - tile x0, so that
// column k lies at dx = k - mx_rel; dy as in the pixel loops. Pixels outside have alpha < 1/255 (the
// pixel loops still test every pixel they touch, so this only has to be conservative). false: none.
inline bool row_chord(float dy, float mx_rel, float ca, float cb, float cc, float kq, int blo, int bhi,
                      int& lo, int& hi) {
  const float q = cb * dy;
  const float disc = q * q - ca * (cc * dy * dy - kq);
  if (disc < 0.0f) return false;
  const float s = std::sqrt(disc);
  const float left = mx_rel + (-q - s) / ca, right = mx_rel + (-q + s) / ca;
  if (!(std::isfinite(left) && std::isfinite(right))) {  // degenerate conic: keep the bounding columns
    lo = blo;
    hi = bhi;
    return blo <= bhi;
  }
  lo = clamp_to_int(std::ceil(left - kColPad), blo, bhi + 1);
  hi = clamp_to_int(std::floor(right + kColPad), blo - 1, bhi);
  return lo <= hi;
}

// First 8-pixel chunk of a row's columns lo..hi: a span narrower than 8 px is one (possibly unaligned)
// chunk; a wider one is walked in aligned chunks up to hi. Chunks never overlap.
inline int first_chunk(int lo, int hi, int ts) {
  return hi - lo < kLanes ? std::min(lo, ts - kLanes) : lo / kLanes * kLanes;
}

// One 8-pixel chunk of an entry's work: offset in the tile buffers, tile row, x of its first pixel, dy.
struct ChunkJob {
  int off, row;
  float x, dy;
};

// Columns lo[i]..hi[i] (empty: lo > hi) of rows r_lo + i, i < n <= 8, as row_chord gives them but 8 rows at
// a time (AVX; else row_chord itself). The vector form multiplies by 1 / ca instead of dividing, a
// difference far inside kColPad; like row_chord it keeps the bounding columns where the chord is not
// finite, so both are conservative.
inline void row_chords8(int n, int r_lo, int y0, float my, float mx_rel, float ca, float cb, float cc, float kq,
                        int blo, int bhi, int32_t* lo, int32_t* hi, float* dy_out) {
#if defined(__AVX__)
  (void)n;
  const vf8 zero = splat(0.0f);
  const vf8 dy = ((kLaneIndex + static_cast<float>(y0 + r_lo)) + 0.5f) - my;
  const vf8 q = cb * dy;
  const vf8 disc = q * q - ca * (cc * dy * dy - kq);
  const vi8 has_chord = ~(disc < zero);  // NaN: keep the row (bounding columns below)
  const vf8 s = (vf8)_mm256_sqrt_ps((__m256)disc);
  const float inv_ca = 1.0f / ca;
  const vf8 left = mx_rel + (-q - s) * inv_ca, right = mx_rel + (-q + s) * inv_ca;
  const vi8 finite = (left > splat(-1e9f)) & (left < splat(1e9f)) & (right > splat(-1e9f)) & (right < splat(1e9f));
  const vf8 lo_c = (vf8)_mm256_ceil_ps((__m256)(left - kColPad));
  const vf8 hi_f = (vf8)_mm256_floor_ps((__m256)(right + kColPad));
  const vf8 flo = splat(static_cast<float>(blo)), fhi = splat(static_cast<float>(bhi));
  vf8 lo_v = vmin(vmax(lo_c, flo), fhi + 1.0f);
  vf8 hi_v = vmin(vmax(hi_f, flo - 1.0f), fhi);
  lo_v = finite ? lo_v : flo;
  hi_v = finite ? hi_v : fhi;
  lo_v = has_chord ? lo_v : fhi + 1.0f;
  hi_v = has_chord ? hi_v : flo - 1.0f;
  vstore_i(lo, __builtin_convertvector(lo_v, vi8));
  vstore_i(hi, __builtin_convertvector(hi_v, vi8));
  vstore(dy_out, dy);
#else
  for (int i = 0; i < n; ++i) {
    const float dy = (static_cast<float>(y0 + r_lo + i) + 0.5f) - my;
    int l, h;
    if (!row_chord(dy, mx_rel, ca, cb, cc, kq, blo, bhi, l, h)) {
      l = bhi + 1;
      h = blo - 1;
    }
    lo[i] = l;
    hi[i] = h;
    dy_out[i] = dy;
  }
#endif
}

// The chunks of one entry, rows r_lo..r_hi with row_key[r] > key_min (rows with pixels left), each row's
// chord (row_chords8) walked as first_chunk() says; an odd count is padded with a dummy chunk at offset
// P, row ts (the caller's buffers have a chunk there that it never reads out). Returns the (even)
// count; jobs needs room for P / 8 + 4.
inline int collect_chunks(ChunkJob* jobs, int r_lo, int r_hi, const int32_t* row_key, int32_t key_min, int y0, float my,
                          float mx_rel, float ca, float cb, float cc, float kq, int c_lo, int c_hi, int x0,
                          int ts, int P) {
  int nj = 0;
  alignas(32) int32_t lo[kLanes], hi[kLanes];
  alignas(32) float dys[kLanes];
  for (int r0 = r_lo; r0 <= r_hi; r0 += kLanes) {
    const int n = std::min(kLanes, r_hi - r0 + 1);
    row_chords8(n, r0, y0, my, mx_rel, ca, cb, cc, kq, c_lo, c_hi, lo, hi, dys);
    for (int i = 0; i < n; ++i) {
      const int r = r0 + i;
      const bool use = row_key[r] > key_min && lo[i] <= hi[i];
      const int c0 = first_chunk(lo[i], hi[i], ts);
      // written unconditionally, kept by the count (branch-free for the usual 0, 1 or 2 chunks)
      jobs[nj] = ChunkJob{r * ts + c0, r, static_cast<float>(x0 + c0), dys[i]};
      jobs[nj + 1] = ChunkJob{r * ts + c0 + kLanes, r, static_cast<float>(x0 + c0 + kLanes), dys[i]};
      int cnt = use ? 1 + (hi[i] >= c0 + kLanes) : 0;
      if (use && hi[i] >= c0 + 2 * kLanes) {  // rows wider than 16 px (tiles of 24 px and more)
        for (int c = c0 + 2 * kLanes; c <= hi[i]; c += kLanes)
          jobs[nj + cnt++] = ChunkJob{r * ts + c, r, static_cast<float>(x0 + c), dys[i]};
      }
      nj += cnt;
    }
  }
  if (nj & 1) {
    jobs[nj] = ChunkJob{P, ts, jobs[nj - 1].x, jobs[nj - 1].dy};
    ++nj;
  }
  return nj;
}

// Lane sums of eight vectors: out[i] = ((v_i0 + v_i1) + (v_i2 + v_i3)) + ((v_i4 + v_i5) + (v_i6 + v_i7)),
// a fixed order (the AVX and the portable code give the same bits).
inline vf8 lane_sums8(const vf8* v) {
#if defined(__AVX__)
  const __m256 h01 = _mm256_hadd_ps(reinterpret_cast<const __m256&>(v[0]), reinterpret_cast<const __m256&>(v[1]));
  const __m256 h23 = _mm256_hadd_ps(reinterpret_cast<const __m256&>(v[2]), reinterpret_cast<const __m256&>(v[3]));
  const __m256 h45 = _mm256_hadd_ps(reinterpret_cast<const __m256&>(v[4]), reinterpret_cast<const __m256&>(v[5]));
  const __m256 h67 = _mm256_hadd_ps(reinterpret_cast<const __m256&>(v[6]), reinterpret_cast<const __m256&>(v[7]));
  const __m256 lo = _mm256_hadd_ps(h01, h23);  // [0:(01+23) 1:.. 2:.. 3:.. | 0:(45+67) 1:.. 2:.. 3:..]
  const __m256 hi = _mm256_hadd_ps(h45, h67);
  const __m256 out = _mm256_add_ps(_mm256_permute2f128_ps(lo, hi, 0x20), _mm256_permute2f128_ps(lo, hi, 0x31));
  return reinterpret_cast<const vf8&>(out);
#else
  vf8 out;
  for (int i = 0; i < kLanes; ++i)
    out[i] = ((v[i][0] + v[i][1]) + (v[i][2] + v[i][3])) + ((v[i][4] + v[i][5]) + (v[i][6] + v[i][7]));
  return out;
#endif
}

// Everything the projection computes for one Gaussian, kept so that the backward can reuse it.
struct ProjState {
  float mc[3];       // camera-space mean
  float u, v;        // x / z, y / z
  float uc, vc;      // clamped to the widened field of view
  bool u_free, v_free;  // the clamp passes gradient
  float J[6];        // [[J00, 0, J02], [0, J11, J12]] stored row-major 2x3
  float qn[4], qnorm;
  float Rq[9];       // rotation of the normalised quaternion
  float M[9];        // Rq diag(scales)
  float cov_cam[9];
  float a, b, c;     // dilated 2-D covariance [[a, b], [b, c]]
  float det;
  bool in_depth;
};

inline void matmul3(const float* A, const float* B, float* C) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j];
}
inline void matmul3_bt(const float* A, const float* B, float* C) {  // A B^T
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[3 * i + j] = A[3 * i] * B[3 * j] + A[3 * i + 1] * B[3 * j + 1] + A[3 * i + 2] * B[3 * j + 2];
}
inline void matmul3_at(const float* A, const float* B, float* C) {  // A^T B
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      C[3 * i + j] = A[i] * B[j] + A[3 + i] * B[3 + j] + A[6 + i] * B[6 + j];
}

inline void project_state(const float* mean, const float* quat, const float* scale, const Cam& cam,
                   ProjState& s) {
  for (int i = 0; i < 3; ++i)
    s.mc[i] = cam.R[3 * i] * mean[0] + cam.R[3 * i + 1] * mean[1] + cam.R[3 * i + 2] * mean[2] + cam.t[i];
  const float z0 = s.mc[2];
  s.in_depth = (z0 >= cam.near_plane) && (z0 <= cam.far_plane);
  const float z = s.in_depth ? z0 : 1.0f;
  s.u = s.mc[0] / z;
  s.v = s.mc[1] / z;
  s.u_free = (s.u >= -cam.lim_x_neg) && (s.u <= cam.lim_x_pos);
  s.v_free = (s.v >= -cam.lim_y_neg) && (s.v <= cam.lim_y_pos);
  s.uc = std::min(std::max(s.u, -cam.lim_x_neg), cam.lim_x_pos);
  s.vc = std::min(std::max(s.v, -cam.lim_y_neg), cam.lim_y_pos);
  const float tx = z * s.uc, ty = z * s.vc;
  s.J[0] = cam.fx / z;
  s.J[1] = 0.0f;
  s.J[2] = -cam.fx * tx / (z * z);
  s.J[3] = 0.0f;
  s.J[4] = cam.fy / z;
  s.J[5] = -cam.fy * ty / (z * z);

  const float nrm = std::sqrt(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]);
  s.qnorm = std::max(nrm, kQuatEps);
  for (int i = 0; i < 4; ++i) s.qn[i] = quat[i] / s.qnorm;
  const float w = s.qn[0], x = s.qn[1], y = s.qn[2], zq = s.qn[3];
  float* R = s.Rq;
  R[0] = 1 - 2 * (y * y + zq * zq); R[1] = 2 * (x * y - w * zq);      R[2] = 2 * (x * zq + w * y);
  R[3] = 2 * (x * y + w * zq);      R[4] = 1 - 2 * (x * x + zq * zq); R[5] = 2 * (y * zq - w * x);
  R[6] = 2 * (x * zq - w * y);      R[7] = 2 * (y * zq + w * x);      R[8] = 1 - 2 * (x * x + y * y);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) s.M[3 * i + j] = R[3 * i + j] * scale[j];
  float cov_world[9], tmp[9];
  matmul3_bt(s.M, s.M, cov_world);
  matmul3(cam.R, cov_world, tmp);
  matmul3_bt(tmp, cam.R, s.cov_cam);
  // cov2d = J cov_cam J^T with J's structural zeros
  const float* S = s.cov_cam;
  const float J00 = s.J[0], J02 = s.J[2], J11 = s.J[4], J12 = s.J[5];
  const float r0[3] = {J00 * S[0] + J02 * S[6], J00 * S[1] + J02 * S[7], J00 * S[2] + J02 * S[8]};
  const float r1[3] = {J11 * S[3] + J12 * S[6], J11 * S[4] + J12 * S[7], J11 * S[5] + J12 * S[8]};
  s.a = r0[0] * J00 + r0[2] * J02 + kEps2d;
  s.b = r0[1] * J11 + r0[2] * J12;
  s.c = r1[1] * J11 + r1[2] * J12 + kEps2d;
  s.det = s.a * s.c - s.b * s.b;
}

inline void check_cpu_float(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

// Stable LSD radix sort of positive float keys (their bit patterns order like uint32).
inline void radix_sort_by_key(std::vector<uint32_t>& keys, std::vector<int32_t>& vals) {
  const size_t n = keys.size();
  std::vector<uint32_t> k2(n);
  std::vector<int32_t> v2(n);
  for (int shift = 0; shift < 32; shift += 8) {
    size_t count[257] = {0};
    for (size_t i = 0; i < n; ++i) ++count[((keys[i] >> shift) & 0xFFu) + 1];
    bool trivial = false;
    for (int d = 1; d <= 256; ++d) trivial |= (count[d] == n);
    if (trivial) continue;  // all keys share this byte
    for (int d = 0; d < 256; ++d) count[d + 1] += count[d];
    for (size_t i = 0; i < n; ++i) {
      const size_t dst = count[(keys[i] >> shift) & 0xFFu]++;
      k2[dst] = keys[i];
      v2[dst] = vals[i];
    }
    keys.swap(k2);
    vals.swap(v2);
  }
}


// 64-byte aligned scratch array: without a known alignment GCC peels scalar iterations off the
// 16-wide row loops (measured: the peeled scalar code dominated the forward).
template <typename T>
class AlignedArray {
 public:
  explicit AlignedArray(size_t n) : n_(n) {
    const size_t bytes = ((std::max<size_t>(n, 1) * sizeof(T) + 63) / 64) * 64;
    p_ = static_cast<T*>(std::aligned_alloc(64, bytes));
    TORCH_CHECK(p_ != nullptr, "out of memory");
  }
  ~AlignedArray() { std::free(p_); }
  AlignedArray(const AlignedArray&) = delete;
  AlignedArray& operator=(const AlignedArray&) = delete;
  T* data() { return p_; }
  T* begin() { return p_; }
  T* end() { return p_ + n_; }
  T& operator[](size_t i) { return p_[i]; }

 private:
  T* p_;
  size_t n_;
};

// A row of a TS-wide tile buffer starts on a (TS * 4)-byte boundary (capped at 64).
template <int TS, typename T>
inline T* row(T* p) {
  if constexpr (TS > 0 && TS % 16 == 0) {
    return static_cast<T*>(__builtin_assume_aligned(p, 64));
  } else if constexpr (TS > 0 && TS % 8 == 0) {
    return static_cast<T*>(__builtin_assume_aligned(p, 32));
  } else {
    return p;
  }
}

}  // namespace sr

// ---- the stages (each in its own file) ----

std::vector<at::Tensor> project(at::Tensor means, at::Tensor quats, at::Tensor scales,
                                   at::Tensor opacities, at::Tensor viewmat, double fx, double fy,
                                   double cx, double cy, int64_t width, int64_t height, double near_plane,
                                   double far_plane, int64_t tile_size, int64_t num_threads);

std::vector<at::Tensor> rasterize_forward(at::Tensor means2d, at::Tensor conics, at::Tensor depths,
                                             at::Tensor radii, at::Tensor rects, at::Tensor row_extent,
                                             at::Tensor opacities, at::Tensor colors, int64_t width,
                                             int64_t height, int64_t tile_size, int64_t num_threads);

std::vector<at::Tensor> rasterize_backward(at::Tensor means2d, at::Tensor conics, at::Tensor depths,
                                              at::Tensor row_extent, at::Tensor opacities,
                                              at::Tensor colors, at::Tensor final_T,
                                              at::Tensor last_entry, at::Tensor tile_offsets,
                                              at::Tensor flat_gid, at::Tensor flat_src,
                                              at::Tensor depth_order, at::Tensor gauss_offsets,
                                              at::Tensor grad_color, at::Tensor grad_depth,
                                              at::Tensor grad_alpha, at::Tensor chunk_start,
                                              at::Tensor chunk_list, int64_t tile_size, int64_t num_threads);

std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor quats, at::Tensor scales,
                                            at::Tensor viewmat, double fx, double fy, double cx, double cy,
                                            int64_t width, int64_t height, double near_plane, double far_plane,
                                            at::Tensor radii, at::Tensor d_means2d, at::Tensor d_conics,
                                            at::Tensor d_depths, int64_t num_threads);
