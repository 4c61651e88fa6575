// Native CPU 3DGS rasterizer: projection, tile binning, compositing and their analytic backward.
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

#include <torch/extension.h>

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

namespace {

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

Cam make_cam(const torch::Tensor& viewmat, double fx, double fy, double cx, double cy, int64_t width,
             int64_t height, double near_plane, double far_plane) {
  TORCH_CHECK(viewmat.sizes() == torch::IntArrayRef({4, 4}), "viewmat must be [4, 4]");
  auto vm = viewmat.to(torch::kCPU, torch::kDouble).contiguous();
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

void project_state(const float* mean, const float* quat, const float* scale, const Cam& cam,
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

void check_cpu_float(const torch::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == torch::kFloat, name, " must be float32");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

// Stable LSD radix sort of positive float keys (their bit patterns order like uint32).
void radix_sort_by_key(std::vector<uint32_t>& keys, std::vector<int32_t>& vals) {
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

// Inputs of the per-tile forward, bundled so that the tile loop can be instantiated per tile size.
struct ForwardTiles {
  int W, H, ts, tiles_x, num_tiles, nc;
  int64_t num_threads;
  const int64_t* toff;
  const int32_t* fg;
  const float *p2, *pc, *pe, *po, *pcol, *pdepth;
  float *oc, *od, *oa, *oT;
  int32_t* ol;
  // vector path: each entry's chunk list, kept for the backward (see rasterize_forward)
  int64_t* ccount;                            // [entries] chunks of each entry (0: none, pre-zeroed)
  std::vector<std::vector<uint16_t>>* tbuf;   // per thread: the chunk offsets of its tiles, in order
  int64_t* tile_src;                          // [tiles, 2]: thread and start in its tbuf
};

// TS > 0 fixes the tile size at compile time, so that the row loops have a constant trip count and
// vectorise without a scalar remainder; TS == 0 is the generic fallback.
template <int TS>
int64_t forward_tiles(const ForwardTiles& a) {
  const int W = a.W, H = a.H, tiles_x = a.tiles_x, num_tiles = a.num_tiles, nc = a.nc;
  const int ts = TS > 0 ? TS : a.ts;
  const int P = ts * ts;
  const int64_t num_threads = a.num_threads;
  const int64_t* toff = a.toff;
  const int32_t* fg = a.fg;
  const float *p2 = a.p2, *pc = a.pc, *pe = a.pe, *po = a.po, *pcol = a.pcol, *pdepth = a.pdepth;
  float *oc = a.oc, *od = a.od, *oa = a.oa, *oT = a.oT;
  int32_t* ol = a.ol;
  int64_t n_contrib = 0;
#pragma omp parallel num_threads(num_threads) reduction(+ : n_contrib)
  {
    FlushDenormals ftz;
    // every per-pixel buffer holds the tile plus one dummy chunk (index P on, never written out) that
    // pads an odd chunk list; its live = 0, so a dummy chunk changes nothing
    const int PS = P + kLanes;
    AlignedArray<float> T(PS), D(PS), live(PS), acc(static_cast<size_t>(nc) * PS), weight(ts);
    AlignedArray<int32_t> last(PS);
    std::fill(T.begin(), T.end(), 0.0f);
    std::fill(D.begin(), D.end(), 0.0f);
    std::fill(live.begin(), live.end(), 0.0f);
    std::fill(last.begin(), last.end(), 0);
    std::vector<int32_t> row_alive(ts + 1, 0);  // [ts]: the dummy chunk's row
    // this thread's chunk buffer, moved out of the shared array while it grows (the vector headers of
    // neighbouring threads share a cache line: pushing through them directly cost 0.7 ms at 20k)
    const int tid = omp_get_thread_num();
    std::vector<uint16_t> my_chunks;
    my_chunks.swap((*a.tbuf)[tid]);
    my_chunks.clear();
    std::vector<ChunkJob> jobs(static_cast<size_t>(P / kLanes) + 4);
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < num_tiles; ++tile) {
      const int x0 = (tile % tiles_x) * ts, y0 = (tile / tiles_x) * ts;
      const int rows = std::min(ts, H - y0), cols = std::min(ts, W - x0);
      const int64_t s0 = toff[tile], count = toff[tile + 1] - s0;
      for (int r = 0; r < ts; ++r) {
        row_alive[r] = r < rows ? cols : 0;
        for (int k = 0; k < ts; ++k) {
          const int p = r * ts + k;
          T[p] = 1.0f;
          D[p] = 0.0f;
          live[p] = (r < rows && k < cols) ? 1.0f : 0.0f;
          last[p] = static_cast<int32_t>(count);
        }
      }
      std::fill(acc.begin(), acc.end(), 0.0f);
      a.tile_src[2 * tile] = tid;
      a.tile_src[2 * tile + 1] = static_cast<int64_t>(my_chunks.size());
      int tile_alive = rows * cols;
      for (int64_t j = 0; j < count && tile_alive > 0; ++j) {
        const int32_t g = fg[s0 + j];
        const float ext = pe[3 * g + 1], ext_x = pe[3 * g], kq = pe[3 * g + 2];
        if (ext < 0.0f) continue;
        const float mx = p2[2 * g], my = p2[2 * g + 1];
        const float ca = pc[3 * g], cb = pc[3 * g + 1], cc = pc[3 * g + 2];
        const float op = po[g], z = pdepth[g];
        const int r_lo = clamp_to_int(std::ceil(my - ext - kRowPad - 0.5f - y0), 0, rows);
        const int r_hi = clamp_to_int(std::floor(my + ext + kRowPad - 0.5f - y0), -1, rows - 1);
        // bounding columns that can reach the Gaussian (the rest have alpha < 1/255)
        const int c_lo = clamp_to_int(std::ceil(mx - ext_x - kRowPad - 0.5f - x0), 0, ts);
        const int c_hi = clamp_to_int(std::floor(mx + ext_x + kRowPad - 0.5f - x0), -1, ts - 1);
        const float mx_rel = (mx - 0.5f) - static_cast<float>(x0);
        const float* col = pcol + static_cast<int64_t>(g) * nc;
        if constexpr (TS > 0 && TS % kLanes == 0) {
          // this entry's 8-pixel chunks (each row's chord, see row_chord), then two chunks per step:
          // they are disjoint, so all loads may precede the stores and the two exp chains can overlap
          // (measured on a 2-core AVX2 machine: within noise of one chunk per step, not slower)
          const int nj = collect_chunks(jobs.data(), r_lo, r_hi, row_alive.data(), 0, y0, my, mx_rel, ca, cb,
                                        cc, kq, c_lo, c_hi, x0, ts, P);
          // kept for the backward: it reaches no pixel outside these chunks (a pixel it reaches was
          // still live here, so its row was listed)
          a.ccount[s0 + j] = nj;
          for (int q = 0; q < nj; ++q) my_chunks.push_back(static_cast<uint16_t>(jobs[q].off));
          const int32_t jj = static_cast<int32_t>(j);
          const vf8 zero = splat(0.0f);
          for (int q = 0; q < nj; q += 2) {
            const ChunkJob* cj = jobs.data() + q;
            vf8 live_v[2];
            vi8 alive[2];
#pragma GCC unroll 2
            for (int u = 0; u < 2; ++u) {
              live_v[u] = vload(live.data() + cj[u].off);
              alive[u] = live_v[u] != zero;
            }
            if (count_true(alive[0] | alive[1]) == 0) continue;  // every pixel here has stopped
            vf8 w[2], t_new[2], d_new[2];
            vi8 stop[2], inc[2], last_new[2];
#pragma GCC unroll 2
            for (int u = 0; u < 2; ++u) {
              const int off = cj[u].off;
              const float dy = cj[u].dy;
              const float dy_term = cc * dy * dy;
              const vf8 dx = ((kLaneIndex + cj[u].x) + 0.5f) - mx;
              const vf8 power = -0.5f * (ca * dx * dx + dy_term) - cb * dx * dy;
              const vf8 gauss = exp_nonpositive(vmin(vmax(power, splat(kPowerFloor)), zero));
              const vf8 alpha = vmin(splat(kAlphaMax), op * gauss);
              const vi8 valid = (power <= zero) & (alpha >= splat(kAlphaMin)) & alive[u];
              const vf8 t_cur = vload(T.data() + off);
              const vf8 t_next = t_cur * (1.0f - alpha);
              stop[u] = valid & (t_next < splat(kTransMin));
              inc[u] = valid & ~stop[u];
              w[u] = inc[u] ? alpha * t_cur : zero;
              d_new[u] = vload(D.data() + off) + w[u] * z;
              t_new[u] = inc[u] ? t_next : t_cur;
              last_new[u] = stop[u] ? splat_i(jj) : vload_i(last.data() + off);
            }
#pragma GCC unroll 2
            for (int u = 0; u < 2; ++u) {
              const int off = cj[u].off;
              vstore(D.data() + off, d_new[u]);
              vstore(T.data() + off, t_new[u]);
              vstore(live.data() + off, stop[u] ? zero : live_v[u]);
              vstore_i(last.data() + off, last_new[u]);
            }
            for (int ch = 0; ch < nc; ++ch) {
              float* Ac = acc.data() + static_cast<size_t>(ch) * PS;
              const float cv = col[ch];
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) vstore(Ac + cj[u].off, vload(Ac + cj[u].off) + w[u] * cv);
            }
#pragma GCC unroll 2
            for (int u = 0; u < 2; ++u) {
              const int nstop = count_true(stop[u]);
              row_alive[cj[u].row] -= nstop;
              tile_alive -= nstop;
              n_contrib += count_true(inc[u]);
            }
          }
          continue;
        }
        for (int r = r_lo; r <= r_hi; ++r) {
          if (row_alive[r] == 0) continue;
          const float dy = (static_cast<float>(y0 + r) + 0.5f) - my;
          float* Tr = row<TS>(T.data() + r * ts);
          float* Dr = row<TS>(D.data() + r * ts);
          float* Lr = row<TS>(live.data() + r * ts);
          int32_t* lastr = row<TS>(last.data() + r * ts);
          float* wr = row<TS>(weight.data());
          const int32_t jj = static_cast<int32_t>(j);
          int nstop = 0, ninc = 0;
          {
            // generic tile size: the same maths, one pixel at a time
          #pragma omp simd reduction(+ : nstop, ninc)
            for (int k = 0; k < ts; ++k) {
              const float dx = (static_cast<float>(x0 + k) + 0.5f) - mx;
              const float power = -0.5f * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
              const float gauss = exp_nonpositive(std::min(std::max(power, kPowerFloor), 0.0f));
              const float alpha = std::min(kAlphaMax, op * gauss);
              const bool valid = (power <= 0.0f) & (alpha >= kAlphaMin) & (Lr[k] != 0.0f);
              const float t_next = Tr[k] * (1.0f - alpha);
              const bool stop = valid & (t_next < kTransMin);
              const bool inc = valid & !stop;
              const float w = inc ? alpha * Tr[k] : 0.0f;
              Dr[k] += w * z;
              Tr[k] = inc ? t_next : Tr[k];
              Lr[k] = stop ? 0.0f : Lr[k];
              lastr[k] = stop ? jj : lastr[k];
              wr[k] = w;
              nstop += stop ? 1 : 0;
              ninc += inc ? 1 : 0;
            }
            if (ninc > 0) {
              for (int ch = 0; ch < nc; ++ch) {
                float* Ar = row<TS>(acc.data() + static_cast<size_t>(ch) * PS + r * ts);
                const float cv = col[ch];
#pragma omp simd
                for (int k = 0; k < ts; ++k) Ar[k] += wr[k] * cv;
              }
            }
          }
          n_contrib += ninc;
          row_alive[r] -= nstop;
          tile_alive -= nstop;
        }
      }
      for (int r = 0; r < rows; ++r) {
        for (int k = 0; k < cols; ++k) {
          const int p = r * ts + k;
          const int64_t pix = static_cast<int64_t>(y0 + r) * W + (x0 + k);
          od[pix] = D[p];
          oa[pix] = 1.0f - T[p];
          oT[pix] = T[p];
          ol[pix] = last[p];
          for (int ch = 0; ch < nc; ++ch) oc[pix * nc + ch] = acc[static_cast<size_t>(ch) * PS + p];
        }
      }
    }
    (*a.tbuf)[tid].swap(my_chunks);
  }
  return n_contrib;
}

// Inputs of the per-tile backward (see ForwardTiles).
struct BackwardTiles {
  int W, H, ts, tiles_x, num_tiles, nc, slot_size;
  int64_t num_threads;
  const int64_t* toff;
  const int32_t *fg, *fs, *pl;
  const float *p2, *pc, *pdepth, *pe, *po, *pcol, *pT, *gc, *gd, *ga;
  float* ps;
  const int64_t* cstart;  // vector path: entry e's chunks are clist[cstart[e] .. cstart[e + 1])
  const int16_t* clist;
};

template <int TS>
void backward_tiles(const BackwardTiles& a) {
  const int W = a.W, H = a.H, tiles_x = a.tiles_x, num_tiles = a.num_tiles, nc = a.nc, slot_size = a.slot_size;
  const int ts = TS > 0 ? TS : a.ts;
  const int P = ts * ts;
  const int64_t num_threads = a.num_threads;
  const int64_t* toff = a.toff;
  const int32_t *fg = a.fg, *fs = a.fs, *pl = a.pl;
  const float *p2 = a.p2, *pc = a.pc, *pdepth = a.pdepth, *pe = a.pe, *po = a.po, *pcol = a.pcol, *pT = a.pT;
  const float *gc = a.gc, *gd = a.gd, *ga = a.ga;
  float* ps = a.ps;
#pragma omp parallel num_threads(num_threads)
  {
    FlushDenormals ftz;
    // the tile plus one dummy chunk from index P on (see forward_tiles), all zero there: last = 0 makes
    // a dummy chunk change nothing
    const int PS = P + kLanes;
    AlignedArray<float> T(PS), Tfin(PS), Sd(PS), gD(PS), gA(PS);
    AlignedArray<float> Sc(static_cast<size_t>(nc) * PS), gC(static_cast<size_t>(nc) * PS);
    AlignedArray<int32_t> last(PS);
    for (AlignedArray<float>* buf : {&T, &Tfin, &Sd, &gD, &gA, &Sc, &gC}) std::fill(buf->begin(), buf->end(), 0.0f);
    std::fill(last.begin(), last.end(), 0);
    std::vector<int32_t> row_last(ts + 1, 0);
    std::vector<ChunkJob> jobs(static_cast<size_t>(P / kLanes) + 4);
    AlignedArray<float> b_valid_(ts), b_Ti_(ts), b_w_(ts), b_inv_(ts), b_dalpha_(ts), b_alpha_(ts), b_gauss_(ts);
    float* b_valid = row<TS>(b_valid_.data());
    float* b_Ti = row<TS>(b_Ti_.data());
    float* b_w = row<TS>(b_w_.data());
    float* b_inv = row<TS>(b_inv_.data());
    float* b_dalpha = row<TS>(b_dalpha_.data());
    float* b_alpha = row<TS>(b_alpha_.data());
    float* b_gauss = row<TS>(b_gauss_.data());
    std::vector<float> dcol(nc);
    std::vector<vf8> acc_col(nc);
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < num_tiles; ++tile) {
      const int x0 = (tile % tiles_x) * ts, y0 = (tile / tiles_x) * ts;
      const int rows = std::min(ts, H - y0), cols = std::min(ts, W - x0);
      const int64_t s0 = toff[tile], count = toff[tile + 1] - s0;
      int32_t max_last = 0;
      for (int r = 0; r < ts; ++r) {
        row_last[r] = 0;
        for (int k = 0; k < ts; ++k) {
          const int p = r * ts + k;
          const bool inside = r < rows && k < cols;
          const int64_t pix = static_cast<int64_t>(y0 + r) * W + (x0 + k);
          T[p] = inside ? pT[pix] : 1.0f;
          Tfin[p] = T[p];
          Sd[p] = 0.0f;
          gD[p] = inside ? gd[pix] : 0.0f;
          gA[p] = inside ? ga[pix] : 0.0f;
          last[p] = inside ? pl[pix] : 0;
          for (int ch = 0; ch < nc; ++ch) {
            Sc[static_cast<size_t>(ch) * PS + p] = 0.0f;
            gC[static_cast<size_t>(ch) * PS + p] = inside ? gc[pix * nc + ch] : 0.0f;
          }
          row_last[r] = std::max(row_last[r], last[p]);
        }
        max_last = std::max(max_last, row_last[r]);
      }
      // entries no pixel reached get zero gradient
      for (int64_t j = max_last; j < count; ++j)
        std::fill(ps + static_cast<int64_t>(fs[s0 + j]) * slot_size,
                  ps + static_cast<int64_t>(fs[s0 + j] + 1) * slot_size, 0.0f);
      for (int64_t j = static_cast<int64_t>(max_last) - 1; j >= 0; --j) {
        const int32_t g = fg[s0 + j];
        float* slot = ps + static_cast<int64_t>(fs[s0 + j]) * slot_size;
        float d_mx = 0, d_my = 0, d_ca = 0, d_cb = 0, d_cc = 0, d_op = 0, d_z = 0;
        std::fill(dcol.begin(), dcol.end(), 0.0f);
        vf8 acc_mx = splat(0.0f), acc_my = acc_mx, acc_ca = acc_mx, acc_cb = acc_mx, acc_cc = acc_mx;
        vf8 acc_op = acc_mx, acc_z = acc_mx;
        std::fill(acc_col.begin(), acc_col.end(), acc_mx);
        const float ext = pe[3 * g + 1], ext_x = pe[3 * g], kq = pe[3 * g + 2];
        if (ext >= 0.0f) {
          const float mx = p2[2 * g], my = p2[2 * g + 1];
          const float ca = pc[3 * g], cb = pc[3 * g + 1], cc = pc[3 * g + 2];
          const float op = po[g], z = pdepth[g];
          const float* col = pcol + static_cast<int64_t>(g) * nc;
          const int r_lo = clamp_to_int(std::ceil(my - ext - kRowPad - 0.5f - y0), 0, rows);
          const int r_hi = clamp_to_int(std::floor(my + ext + kRowPad - 0.5f - y0), -1, rows - 1);
          // bounding columns that can reach the Gaussian (the rest have alpha < 1/255)
          const int c_lo = clamp_to_int(std::ceil(mx - ext_x - kRowPad - 0.5f - x0), 0, ts);
          const int c_hi = clamp_to_int(std::floor(mx + ext_x + kRowPad - 0.5f - x0), -1, ts - 1);
          const float mx_rel = (mx - 0.5f) - static_cast<float>(x0);
          const int32_t jj = static_cast<int32_t>(j);
          if constexpr (TS > 0 && TS % kLanes == 0) {
            // this entry's 8-pixel chunks, two per step (see forward_tiles); per chunk one fused pass:
            // T before this Gaussian, dL/dalpha (alpha, depth and colour parts), suffix sums, then
            // alpha -> opacity and power -> mean2d / conic, into lane accumulators in chunk order
            // the forward's chunk list of this entry (offsets in the tile; P: the dummy chunk, row ts)
            const int64_t c_begin = a.cstart[s0 + j];
            const int nj = static_cast<int>(a.cstart[s0 + j + 1] - c_begin);
            for (int q = 0; q < nj; ++q) {
              const int off = static_cast<uint16_t>(a.clist[c_begin + q]);
              const int r = off / ts, c0 = off - r * ts;
              jobs[q] = ChunkJob{off, r, static_cast<float>(x0 + c0), (static_cast<float>(y0 + r) + 0.5f) - my};
            }
            if (nj == 0) {  // the entry's rect touches the tile, its alpha >= 1/255 ellipse does not
              std::fill(slot, slot + slot_size, 0.0f);
              continue;
            }
            const vf8 zero = splat(0.0f);
            for (int q = 0; q < nj; q += 2) {
              const ChunkJob* cj = jobs.data() + q;
              vi8 reached[2];
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) reached[u] = splat_i(jj) < vload_i(last.data() + cj[u].off);
              if (count_true(reached[0] | reached[1]) == 0) continue;  // no pixel here reached this entry
              vf8 dx[2], alpha[2], gauss[2], inv[2], t_i[2], w_valid[2], dalpha[2], sd_new[2], t_new[2];
              vi8 valid[2];
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) {
                const int off = cj[u].off;
                const float dy = cj[u].dy;
                const float dy_term = cc * dy * dy;
                dx[u] = ((kLaneIndex + cj[u].x) + 0.5f) - mx;
                const vf8 power = -0.5f * (ca * dx[u] * dx[u] + dy_term) - cb * dx[u] * dy;
                gauss[u] = exp_nonpositive(vmin(vmax(power, splat(kPowerFloor)), zero));
                alpha[u] = vmin(splat(kAlphaMax), op * gauss[u]);
                valid[u] = reached[u] & (power <= zero) & (alpha[u] >= splat(kAlphaMin));
                inv[u] = 1.0f / (1.0f - alpha[u]);
                const vf8 t_cur = vload(T.data() + off);
                t_i[u] = t_cur * inv[u];
                const vf8 w = alpha[u] * t_i[u];
                const vf8 gd_v = vload(gD.data() + off), sd_v = vload(Sd.data() + off);
                dalpha[u] = vload(gA.data() + off) * vload(Tfin.data() + off) * inv[u] +
                            gd_v * (t_i[u] * z - sd_v * inv[u]);
                w_valid[u] = valid[u] ? w : zero;
                acc_z += w_valid[u] * gd_v;
                sd_new[u] = sd_v + w_valid[u] * z;
                t_new[u] = valid[u] ? t_i[u] : t_cur;
              }
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) {
                vstore(Sd.data() + cj[u].off, sd_new[u]);
                vstore(T.data() + cj[u].off, t_new[u]);
              }
              for (int ch = 0; ch < nc; ++ch) {
                const float cv = col[ch];
                const float* Gc = gC.data() + static_cast<size_t>(ch) * PS;
                float* Scp = Sc.data() + static_cast<size_t>(ch) * PS;
                vf8 gc_v[2], sc_v[2];
#pragma GCC unroll 2
                for (int u = 0; u < 2; ++u) {
                  gc_v[u] = vload(Gc + cj[u].off);
                  sc_v[u] = vload(Scp + cj[u].off);
                }
#pragma GCC unroll 2
                for (int u = 0; u < 2; ++u) {
                  dalpha[u] += gc_v[u] * (t_i[u] * cv - sc_v[u] * inv[u]);
                  acc_col[ch] += w_valid[u] * gc_v[u];
                  vstore(Scp + cj[u].off, sc_v[u] + w_valid[u] * cv);
                }
              }
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) {
                const float dy = cj[u].dy;
                const vi8 live_grad = valid[u] & (op * gauss[u] <= splat(kAlphaMax));
                const vf8 da = live_grad ? dalpha[u] : zero;
                const vf8 dpower = da * alpha[u];
                acc_op += da * gauss[u];
                acc_mx += dpower * (ca * dx[u] + cb * dy);
                acc_my += dpower * (cc * dy + cb * dx[u]);
                acc_ca += -0.5f * dpower * dx[u] * dx[u];
                acc_cc += -0.5f * dpower * dy * dy;
                acc_cb += -dpower * dx[u] * dy;
              }
            }
          } else {
            for (int r = r_lo; r <= r_hi; ++r) {
              if (row_last[r] <= jj) continue;
              const float dy = (static_cast<float>(y0 + r) + 0.5f) - my;
              float* Tr = row<TS>(T.data() + r * ts);
              const float* Tfr = row<TS>(Tfin.data() + r * ts);
              float* Sdr = row<TS>(Sd.data() + r * ts);
              const float* gDr = row<TS>(gD.data() + r * ts);
              const float* gAr = row<TS>(gA.data() + r * ts);
              const int32_t* lastr = row<TS>(last.data() + r * ts);
              {
                int nvalid = 0;
                // pass 1 (vectorised): the same alpha as the forward, T before this Gaussian, the
                // depth/alpha part of dL/dalpha, depth suffix sums
#pragma omp simd reduction(+ : nvalid, d_z)
                for (int k = 0; k < ts; ++k) {
                  const float dx = (static_cast<float>(x0 + k) + 0.5f) - mx;
                  const float power = -0.5f * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
                  const float gauss = exp_nonpositive(std::min(std::max(power, kPowerFloor), 0.0f));
                  const float alpha = std::min(kAlphaMax, op * gauss);
                  const bool valid = (jj < lastr[k]) & (power <= 0.0f) & (alpha >= kAlphaMin);
                  const float inv = 1.0f / (1.0f - alpha);
                  const float t_i = Tr[k] * inv;
                  const float w = alpha * t_i;
                  const float dalpha = gAr[k] * Tfr[k] * inv + gDr[k] * (t_i * z - Sdr[k] * inv);
                  d_z += valid ? w * gDr[k] : 0.0f;
                  Sdr[k] += valid ? w * z : 0.0f;
                  Tr[k] = valid ? t_i : Tr[k];
                  b_valid[k] = valid ? 1.0f : 0.0f;
                  b_Ti[k] = t_i;
                  b_w[k] = w;
                  b_inv[k] = inv;
                  b_dalpha[k] = dalpha;
                  b_alpha[k] = alpha;
                  b_gauss[k] = gauss;
                  nvalid += valid ? 1 : 0;
                }
                if (nvalid == 0) continue;
                // pass 2 (vectorised per channel): colour part of dL/dalpha, dL/dc, colour suffix sums
                for (int ch = 0; ch < nc; ++ch) {
                  const float cv = col[ch];
                  const float* gCr = row<TS>(gC.data() + static_cast<size_t>(ch) * PS + r * ts);
                  float* Scr = row<TS>(Sc.data() + static_cast<size_t>(ch) * PS + r * ts);
                  float dc = 0.0f;
#pragma omp simd reduction(+ : dc)
                  for (int k = 0; k < ts; ++k) {
                    const bool valid = b_valid[k] != 0.0f;
                    b_dalpha[k] += gCr[k] * (b_Ti[k] * cv - Scr[k] * b_inv[k]);
                    const float w = valid ? b_w[k] : 0.0f;
                    dc += w * gCr[k];
                    Scr[k] += w * cv;
                  }
                  dcol[ch] += dc;
                }
                // pass 3 (vectorised): alpha -> opacity, power -> mean2d, conic
#pragma omp simd reduction(+ : d_mx, d_my, d_ca, d_cb, d_cc, d_op)
                for (int k = 0; k < ts; ++k) {
                  const float dx = (static_cast<float>(x0 + k) + 0.5f) - mx;
                  const bool live_grad = (b_valid[k] != 0.0f) & (op * b_gauss[k] <= kAlphaMax);
                  const float dalpha = live_grad ? b_dalpha[k] : 0.0f;
                  const float dpower = dalpha * b_alpha[k];
                  d_op += dalpha * b_gauss[k];
                  d_mx += dpower * (ca * dx + cb * dy);
                  d_my += dpower * (cc * dy + cb * dx);
                  d_ca += -0.5f * dpower * dx * dx;
                  d_cc += -0.5f * dpower * dy * dy;
                  d_cb += -dpower * dx * dy;
                }
              }
            }
          }
        }
        if constexpr (TS > 0 && TS % kLanes == 0) {
          // all lane sums of this entry at once, eight accumulators per transposing reduction
          vf8 group[kLanes] = {acc_mx, acc_my, acc_ca, acc_cb, acc_cc, acc_op, acc_z,
                               nc > 0 ? acc_col[0] : splat(0.0f)};
          const vf8 first = lane_sums8(group);
          std::memcpy(slot, &first, sizeof(first));
          for (int ch0 = 1; ch0 < nc; ch0 += kLanes) {
            const int n_here = std::min(kLanes, nc - ch0);
            for (int q = 0; q < kLanes; ++q) group[q] = q < n_here ? acc_col[ch0 + q] : splat(0.0f);
            const vf8 sums = lane_sums8(group);
            std::memcpy(slot + kSlotBase + ch0, &sums, sizeof(float) * n_here);
          }
        } else {
          slot[0] = d_mx;
          slot[1] = d_my;
          slot[2] = d_ca;
          slot[3] = d_cb;
          slot[4] = d_cc;
          slot[5] = d_op;
          slot[6] = d_z;
          for (int ch = 0; ch < nc; ++ch) slot[kSlotBase + ch] = dcol[ch];
        }
      }
    }
  }

}

}  // namespace

// ---------------------------------------------------------------------------------------------------
// Projection

std::vector<torch::Tensor> project(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                   torch::Tensor opacities, torch::Tensor viewmat, double fx, double fy,
                                   double cx, double cy, int64_t width, int64_t height, double near_plane,
                                   double far_plane, int64_t tile_size, int64_t num_threads) {
  check_cpu_float(means, "means");
  check_cpu_float(quats, "quats");
  check_cpu_float(scales, "scales");
  check_cpu_float(opacities, "opacities");
  const int64_t n = means.size(0);
  const Cam cam = make_cam(viewmat, fx, fy, cx, cy, width, height, near_plane, far_plane);
  const int ts = static_cast<int>(tile_size);
  const int tiles_x = static_cast<int>((width + ts - 1) / ts), tiles_y = static_cast<int>((height + ts - 1) / ts);
  auto f32 = means.options();
  auto means2d = torch::zeros({n, 2}, f32);
  auto conics = torch::zeros({n, 3}, f32);
  auto depths = torch::empty({n}, f32);
  auto radii = torch::zeros({n}, f32.dtype(torch::kInt));
  auto rects = torch::zeros({n, 4}, f32.dtype(torch::kInt));
  // (x, y) half-extents of the alpha >= 1/255 region and that ellipse's bound kq (row_chord); -1: none
  auto row_extent = torch::full({n, 3}, -1.0f, f32);
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* ps = scales.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  float* p2 = means2d.data_ptr<float>();
  float* pc = conics.data_ptr<float>();
  float* pd = depths.data_ptr<float>();
  int32_t* pr = radii.data_ptr<int32_t>();
  int32_t* prect = rects.data_ptr<int32_t>();
  float* pe = row_extent.data_ptr<float>();

#pragma omp parallel for schedule(static) num_threads(num_threads) if (n >= kMinParallelItems)
  for (int64_t i = 0; i < n; ++i) {
    ProjState s;
    project_state(pm + 3 * i, pq + 4 * i, ps + 3 * i, cam, s);
    pd[i] = s.mc[2];
    if (!s.in_depth || !(s.det > 0.0f)) continue;
    const float half_trace = 0.5f * (s.a + s.c);
    const float lam = half_trace + std::sqrt(std::max(half_trace * half_trace - s.det, 0.0f));
    const float radius = std::ceil(3.0f * std::sqrt(std::max(lam, 0.0f)));
    const float mx = cam.fx * s.u + cam.cx, my = cam.fy * s.v + cam.cy;
    const bool on_image = (mx + radius > 0) && (mx - radius < width) && (my + radius > 0) && (my - radius < height);
    if (!on_image || !std::isfinite(radius)) continue;
    p2[2 * i] = mx;
    p2[2 * i + 1] = my;
    pc[3 * i] = s.c / s.det;
    pc[3 * i + 1] = -s.b / s.det;
    pc[3 * i + 2] = s.a / s.det;
    pr[i] = static_cast<int32_t>(radius);
    const float fts = static_cast<float>(ts);
    auto clampi = [](float v, int hi) { return static_cast<int32_t>(std::min(std::max(v, 0.0f), static_cast<float>(hi))); };
    prect[4 * i] = clampi(std::floor((mx - radius) / fts), tiles_x);
    prect[4 * i + 1] = clampi(std::ceil((mx + radius) / fts), tiles_x);
    prect[4 * i + 2] = clampi(std::floor((my - radius) / fts), tiles_y);
    prect[4 * i + 3] = clampi(std::ceil((my + radius) / fts), tiles_y);
    // Pixels farther than this from the mean have alpha < 1/255: d^T conic d <= 2 ln(255 opacity)
    // bounds |dy| by sqrt(2 ln(255 opacity) cov_yy) and |dx| by sqrt(2 ln(255 opacity) cov_xx).
    const float k = 2.0f * std::log(255.0f * po[i]);
    if (k > 0.0f) {
      pe[3 * i] = std::sqrt(k * s.a);
      pe[3 * i + 1] = std::sqrt(k * s.c);
      pe[3 * i + 2] = k + kChordSlack * (k + 1.0f);
    }
  }
  return {means2d, conics, depths, radii, rects, row_extent};
}

// ---------------------------------------------------------------------------------------------------
// Forward compositing

std::vector<torch::Tensor> rasterize_forward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor depths,
                                             torch::Tensor radii, torch::Tensor rects, torch::Tensor row_extent,
                                             torch::Tensor opacities, torch::Tensor colors, int64_t width,
                                             int64_t height, int64_t tile_size, int64_t num_threads) {
  check_cpu_float(means2d, "means2d");
  check_cpu_float(conics, "conics");
  check_cpu_float(depths, "depths");
  check_cpu_float(row_extent, "row_extent");
  check_cpu_float(opacities, "opacities");
  check_cpu_float(colors, "colors");
  const int64_t n = means2d.size(0);
  const int nc = static_cast<int>(colors.size(1));
  const int ts = static_cast<int>(tile_size);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const int tiles_x = (W + ts - 1) / ts, tiles_y = (H + ts - 1) / ts;
  const int num_tiles = tiles_x * tiles_y;
  const int32_t* pr = radii.data_ptr<int32_t>();
  const int32_t* prect = rects.data_ptr<int32_t>();
  const float* pdepth = depths.data_ptr<float>();

  // --- binning: visible Gaussians by depth (stable, ties by index), entries in that order, then a
  // stable counting sort by tile, so each tile's list is front to back.
  std::vector<int32_t> order;
  std::vector<uint32_t> keys;
  order.reserve(n);
  keys.reserve(n);
  for (int64_t i = 0; i < n; ++i) {
    if (pr[i] > 0) {
      order.push_back(static_cast<int32_t>(i));
      uint32_t bits;
      std::memcpy(&bits, pdepth + i, sizeof(bits));
      keys.push_back(bits);
    }
  }
  radix_sort_by_key(keys, order);
  const int64_t nv = static_cast<int64_t>(order.size());
  auto i64 = torch::TensorOptions().dtype(torch::kLong);
  auto i32 = torch::TensorOptions().dtype(torch::kInt);
  auto gauss_offsets = torch::empty({nv + 1}, i64);  // entries of depth rank r: [off[r], off[r + 1])
  int64_t* goff = gauss_offsets.data_ptr<int64_t>();
  goff[0] = 0;
  for (int64_t r = 0; r < nv; ++r) {
    const int32_t* rc = prect + 4 * order[r];
    goff[r + 1] = goff[r] + static_cast<int64_t>(rc[1] - rc[0]) * (rc[3] - rc[2]);
  }
  const int64_t m = goff[nv];
  std::vector<int32_t> entry_tile(m);
#pragma omp parallel for schedule(static) num_threads(num_threads) if (nv >= kMinParallelItems)
  for (int64_t r = 0; r < nv; ++r) {
    const int32_t* rc = prect + 4 * order[r];
    int64_t e = goff[r];
    for (int ty = rc[2]; ty < rc[3]; ++ty)
      for (int tx = rc[0]; tx < rc[1]; ++tx) entry_tile[e++] = ty * tiles_x + tx;
  }
  auto tile_offsets = torch::zeros({num_tiles + 1}, i64);
  int64_t* toff = tile_offsets.data_ptr<int64_t>();
  for (int64_t e = 0; e < m; ++e) ++toff[entry_tile[e] + 1];
  for (int t = 0; t < num_tiles; ++t) toff[t + 1] += toff[t];
  auto flat_gid = torch::empty({m}, i32);  // gaussian of each tile-sorted entry
  auto flat_src = torch::empty({m}, i32);  // its index in rank order (= gradient slot)
  auto depth_order = torch::from_blob(order.data(), {nv}, i32).clone();
  {
    int32_t* fg = flat_gid.data_ptr<int32_t>();
    int32_t* fs = flat_src.data_ptr<int32_t>();
    std::vector<int64_t> cursor(toff, toff + num_tiles);
    for (int64_t r = 0; r < nv; ++r) {
      for (int64_t e = goff[r]; e < goff[r + 1]; ++e) {
        const int64_t dst = cursor[entry_tile[e]]++;
        fg[dst] = order[r];
        fs[dst] = static_cast<int32_t>(e);
      }
    }
  }

  // --- compositing, one tile per task
  auto f32 = colors.options();
  auto out_color = torch::empty({H, W, nc}, f32);
  auto out_depth = torch::empty({H, W}, f32);
  auto out_alpha = torch::empty({H, W}, f32);
  auto final_T = torch::empty({H, W}, f32);
  auto last_entry = torch::empty({H, W}, i32);  // per pixel: tile-list index it stopped at (excluded)
  int64_t n_contrib = 0;
  const float* p2 = means2d.data_ptr<float>();
  const float* pc = conics.data_ptr<float>();
  const float* pe = row_extent.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  const float* pcol = colors.data_ptr<float>();
  const int32_t* fg = flat_gid.data_ptr<int32_t>();
  float* oc = out_color.data_ptr<float>();
  float* od = out_depth.data_ptr<float>();
  float* oa = out_alpha.data_ptr<float>();
  float* oT = final_T.data_ptr<float>();
  int32_t* ol = last_entry.data_ptr<int32_t>();
  // the per-thread chunk buffers live on between calls, so that their capacity is reused (measured: no
  // clear difference to fresh ones at 20k); calls hold the GIL, the mutex guards callers that do not
  static std::mutex tbuf_mutex;
  static std::vector<std::vector<uint16_t>> tbuf;
  std::lock_guard<std::mutex> tbuf_lock(tbuf_mutex);
  if (tbuf.size() < static_cast<size_t>(std::max<int64_t>(num_threads, 1)))
    tbuf.resize(static_cast<size_t>(std::max<int64_t>(num_threads, 1)));
  auto chunk_start = torch::zeros({m + 1}, i64);  // counts at [e + 1] first, then their prefix sums
  int64_t* cs = chunk_start.data_ptr<int64_t>();
  std::vector<int64_t> tile_src(2 * static_cast<size_t>(num_tiles), 0);
  const ForwardTiles fwd_args{W, H, ts, tiles_x, num_tiles, nc, num_threads, toff, fg,
                              p2, pc, pe, po, pcol, pdepth, oc, od, oa, oT, ol,
                              cs + 1, &tbuf, tile_src.data()};
  switch (ts) {
    case 8: n_contrib = forward_tiles<8>(fwd_args); break;
    case 16: n_contrib = forward_tiles<16>(fwd_args); break;
    case 32: n_contrib = forward_tiles<32>(fwd_args); break;
    default: n_contrib = forward_tiles<0>(fwd_args); break;
  }
  auto contrib = torch::full({1}, n_contrib, i64);
  // the entries' chunk lists (vector path; empty otherwise), concatenated in entry order, for the backward
  for (int64_t e = 0; e < m; ++e) cs[e + 1] += cs[e];
  auto chunk_list = torch::empty({cs[m]}, torch::TensorOptions().dtype(torch::kInt16));
  int16_t* cl = chunk_list.data_ptr<int16_t>();
#pragma omp parallel for schedule(static) num_threads(num_threads) if (m >= kMinParallelItems)
  for (int tile = 0; tile < num_tiles; ++tile) {
    const int64_t begin = cs[toff[tile]], len = cs[toff[tile + 1]] - begin;
    if (len > 0)
      std::memcpy(cl + begin, tbuf[tile_src[2 * tile]].data() + tile_src[2 * tile + 1], sizeof(int16_t) * len);
  }
  return {out_color, out_depth, out_alpha, final_T, last_entry, tile_offsets, flat_gid,
          flat_src,  depth_order, gauss_offsets, contrib, chunk_start, chunk_list};
}

// ---------------------------------------------------------------------------------------------------
// Backward compositing

std::vector<torch::Tensor> rasterize_backward(torch::Tensor means2d, torch::Tensor conics, torch::Tensor depths,
                                              torch::Tensor row_extent, torch::Tensor opacities,
                                              torch::Tensor colors, torch::Tensor final_T,
                                              torch::Tensor last_entry, torch::Tensor tile_offsets,
                                              torch::Tensor flat_gid, torch::Tensor flat_src,
                                              torch::Tensor depth_order, torch::Tensor gauss_offsets,
                                              torch::Tensor grad_color, torch::Tensor grad_depth,
                                              torch::Tensor grad_alpha, torch::Tensor chunk_start,
                                              torch::Tensor chunk_list, int64_t tile_size, int64_t num_threads) {
  check_cpu_float(grad_color, "grad_color");
  check_cpu_float(grad_depth, "grad_depth");
  check_cpu_float(grad_alpha, "grad_alpha");
  const int64_t n = means2d.size(0);
  const int nc = static_cast<int>(colors.size(1));
  const int H = static_cast<int>(final_T.size(0)), W = static_cast<int>(final_T.size(1));
  const int ts = static_cast<int>(tile_size);
  const int tiles_x = (W + ts - 1) / ts, tiles_y = (H + ts - 1) / ts;
  const int num_tiles = tiles_x * tiles_y;
  const int slot_size = kSlotBase + nc;
  const int64_t m = flat_gid.size(0);
  auto f32 = colors.options();
  auto slots = torch::empty({m, slot_size}, f32);
  float* ps = slots.data_ptr<float>();

  const float* p2 = means2d.data_ptr<float>();
  const float* pc = conics.data_ptr<float>();
  const float* pdepth = depths.data_ptr<float>();
  const float* pe = row_extent.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  const float* pcol = colors.data_ptr<float>();
  const float* pT = final_T.data_ptr<float>();
  const int32_t* pl = last_entry.data_ptr<int32_t>();
  const int64_t* toff = tile_offsets.data_ptr<int64_t>();
  const int32_t* fg = flat_gid.data_ptr<int32_t>();
  const int32_t* fs = flat_src.data_ptr<int32_t>();
  const float* gc = grad_color.data_ptr<float>();
  const float* gd = grad_depth.data_ptr<float>();
  const float* ga = grad_alpha.data_ptr<float>();

  TORCH_CHECK(chunk_start.numel() == m + 1 && chunk_start.scalar_type() == torch::kLong &&
                  chunk_list.scalar_type() == torch::kShort,
              "chunk_start / chunk_list must be rasterize_forward's");
  const BackwardTiles bwd_args{W, H, ts, tiles_x, num_tiles, nc, slot_size, num_threads, toff, fg, fs, pl,
                               p2, pc, pdepth, pe, po, pcol, pT, gc, gd, ga, ps,
                               chunk_start.data_ptr<int64_t>(), chunk_list.data_ptr<int16_t>()};
  switch (ts) {
    case 8: backward_tiles<8>(bwd_args); break;
    case 16: backward_tiles<16>(bwd_args); break;
    case 32: backward_tiles<32>(bwd_args); break;
    default: backward_tiles<0>(bwd_args); break;
  }

  // per-Gaussian sums of the entry slots (each Gaussian's entries are contiguous in rank order)
  auto d_means2d = torch::zeros({n, 2}, f32);
  auto d_conics = torch::zeros({n, 3}, f32);
  auto d_opacities = torch::zeros({n}, f32);
  auto d_depths = torch::zeros({n}, f32);
  auto d_colors = torch::zeros({n, nc}, f32);
  const int32_t* ord = depth_order.data_ptr<int32_t>();
  const int64_t* goff = gauss_offsets.data_ptr<int64_t>();
  const int64_t nv = depth_order.size(0);
  float* dm = d_means2d.data_ptr<float>();
  float* dcn = d_conics.data_ptr<float>();
  float* dop = d_opacities.data_ptr<float>();
  float* ddp = d_depths.data_ptr<float>();
  float* dcl = d_colors.data_ptr<float>();
#pragma omp parallel num_threads(num_threads) if (nv >= kMinParallelItems)
  {
  std::vector<float> sum(slot_size);
#pragma omp for schedule(static)
  for (int64_t r = 0; r < nv; ++r) {
    const int64_t g = ord[r];
    std::fill(sum.begin(), sum.end(), 0.0f);
    for (int64_t e = goff[r]; e < goff[r + 1]; ++e) {
      const float* slot = ps + e * slot_size;
      for (int q = 0; q < slot_size; ++q) sum[q] += slot[q];
    }
    dm[2 * g] = sum[0];
    dm[2 * g + 1] = sum[1];
    dcn[3 * g] = sum[2];
    dcn[3 * g + 1] = sum[3];
    dcn[3 * g + 2] = sum[4];
    dop[g] = sum[5];
    ddp[g] = sum[6];
    for (int ch = 0; ch < nc; ++ch) dcl[g * nc + ch] = sum[kSlotBase + ch];
  }
  }
  return {d_means2d, d_conics, d_opacities, d_depths, d_colors};
}

// ---------------------------------------------------------------------------------------------------
// Backward projection

std::vector<torch::Tensor> project_backward(torch::Tensor means, torch::Tensor quats, torch::Tensor scales,
                                            torch::Tensor viewmat, double fx, double fy, double cx, double cy,
                                            int64_t width, int64_t height, double near_plane, double far_plane,
                                            torch::Tensor radii, torch::Tensor d_means2d, torch::Tensor d_conics,
                                            torch::Tensor d_depths, int64_t num_threads) {
  const int64_t n = means.size(0);
  const Cam cam = make_cam(viewmat, fx, fy, cx, cy, width, height, near_plane, far_plane);
  auto f32 = means.options();
  auto d_means = torch::zeros({n, 3}, f32);
  auto d_quats = torch::zeros({n, 4}, f32);
  auto d_scales = torch::zeros({n, 3}, f32);
  const float* pm = means.data_ptr<float>();
  const float* pq = quats.data_ptr<float>();
  const float* pscale = scales.data_ptr<float>();
  const int32_t* pr = radii.data_ptr<int32_t>();
  const float* g2 = d_means2d.data_ptr<float>();
  const float* gcn = d_conics.data_ptr<float>();
  const float* gz = d_depths.data_ptr<float>();
  float* om = d_means.data_ptr<float>();
  float* oq = d_quats.data_ptr<float>();
  float* os = d_scales.data_ptr<float>();

#pragma omp parallel for schedule(static) num_threads(num_threads) if (n >= kMinParallelItems)
  for (int64_t i = 0; i < n; ++i) {
    if (pr[i] <= 0) continue;
    ProjState s;
    project_state(pm + 3 * i, pq + 4 * i, pscale + 3 * i, cam, s);
    const float z = s.mc[2];
    // conic = (c, -b, a) / det  ->  dL/d(a, b, c) of the dilated 2-D covariance
    const float A = s.a, B = s.b, C = s.c, det = s.det;
    const float ga = gcn[3 * i], gb = gcn[3 * i + 1], gcc = gcn[3 * i + 2];
    const float id = 1.0f / det, id2 = id * id;
    const float dA = -ga * C * C * id2 + gb * B * C * id2 + gcc * (id - A * C * id2);
    const float dB = 2.0f * ga * B * C * id2 + gb * (-id - 2.0f * B * B * id2) + 2.0f * gcc * A * B * id2;
    const float dC = ga * (id - C * A * id2) + gb * B * A * id2 - gcc * A * A * id2;
    const float G[4] = {dA, 0.5f * dB, 0.5f * dB, dC};  // symmetric dL/dcov2d
    // J as a full 2x3 matrix
    const float J[6] = {s.J[0], 0.0f, s.J[2], 0.0f, s.J[4], s.J[5]};
    // dL/dcov_cam = J^T G J
    float GJ[6];
    for (int r = 0; r < 2; ++r)
      for (int c = 0; c < 3; ++c) GJ[3 * r + c] = G[2 * r] * J[c] + G[2 * r + 1] * J[3 + c];
    float d_cov_cam[9];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) d_cov_cam[3 * r + c] = J[r] * GJ[c] + J[3 + r] * GJ[3 + c];
    // dL/dJ = 2 G J cov_cam
    float dJ[6];
    for (int r = 0; r < 2; ++r)
      for (int c = 0; c < 3; ++c) {
        const float* S = s.cov_cam;
        dJ[3 * r + c] = 2.0f * (GJ[3 * r] * S[c] + GJ[3 * r + 1] * S[3 + c] + GJ[3 * r + 2] * S[6 + c]);
      }
    // cov_cam = Rc cov_world Rc^T  ->  dL/dcov_world = Rc^T d Rc
    float tmp[9], d_cov_world[9];
    matmul3_at(cam.R, d_cov_cam, tmp);
    matmul3(tmp, cam.R, d_cov_world);
    // cov_world = M M^T, dL/dM = (D + D^T) M
    float Dsym[9];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) Dsym[3 * r + c] = d_cov_world[3 * r + c] + d_cov_world[3 * c + r];
    float dM[9];
    matmul3(Dsym, s.M, dM);
    // M = R diag(s)
    float dR[9];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) dR[3 * r + c] = dM[3 * r + c] * pscale[3 * i + c];
    for (int c = 0; c < 3; ++c) os[3 * i + c] = dM[c] * s.Rq[c] + dM[3 + c] * s.Rq[3 + c] + dM[6 + c] * s.Rq[6 + c];
    const float w = s.qn[0], x = s.qn[1], y = s.qn[2], zq = s.qn[3];
    float dq[4];
    dq[0] = 2.0f * (-zq * dR[1] + y * dR[2] + zq * dR[3] - x * dR[5] - y * dR[6] + x * dR[7]);
    dq[1] = 2.0f * (y * dR[1] + zq * dR[2] + y * dR[3] - 2.0f * x * dR[4] - w * dR[5] + zq * dR[6] + w * dR[7] -
                    2.0f * x * dR[8]);
    dq[2] = 2.0f * (-2.0f * y * dR[0] + x * dR[1] + w * dR[2] + x * dR[3] + zq * dR[5] - w * dR[6] + zq * dR[7] -
                    2.0f * y * dR[8]);
    dq[3] = 2.0f * (-2.0f * zq * dR[0] - w * dR[1] + x * dR[2] + w * dR[3] - 2.0f * zq * dR[4] + y * dR[5] +
                    x * dR[6] + y * dR[7]);
    // q_n = q / max(|q|, eps)
    const float raw_norm = std::sqrt(pq[4 * i] * pq[4 * i] + pq[4 * i + 1] * pq[4 * i + 1] +
                                     pq[4 * i + 2] * pq[4 * i + 2] + pq[4 * i + 3] * pq[4 * i + 3]);
    if (raw_norm > kQuatEps) {
      const float dot = s.qn[0] * dq[0] + s.qn[1] * dq[1] + s.qn[2] * dq[2] + s.qn[3] * dq[3];
      for (int k = 0; k < 4; ++k) oq[4 * i + k] = (dq[k] - s.qn[k] * dot) / s.qnorm;
    } else {
      for (int k = 0; k < 4; ++k) oq[4 * i + k] = dq[k] / s.qnorm;
    }

    // camera-space mean: mean2d, J (through the field-of-view clamp), depth
    float dt[3] = {0.0f, 0.0f, 0.0f};
    const float du = g2[2 * i] * cam.fx, dv = g2[2 * i + 1] * cam.fy;
    float d_u = du, d_v = dv;
    dt[2] += -dJ[0] * cam.fx / (z * z) - dJ[4] * cam.fy / (z * z);
    const float tx = z * s.uc, ty = z * s.vc;
    const float d_tx = -dJ[2] * cam.fx / (z * z), d_ty = -dJ[5] * cam.fy / (z * z);
    dt[2] += dJ[2] * 2.0f * cam.fx * tx / (z * z * z) + dJ[5] * 2.0f * cam.fy * ty / (z * z * z);
    dt[2] += d_tx * s.uc + d_ty * s.vc;  // t' = z clamp(u)
    if (s.u_free) d_u += d_tx * z;
    if (s.v_free) d_v += d_ty * z;
    dt[0] += d_u / z;
    dt[1] += d_v / z;
    dt[2] += -(d_u * s.u + d_v * s.v) / z;
    dt[2] += gz[i];
    for (int c = 0; c < 3; ++c) om[3 * i + c] = cam.R[c] * dt[0] + cam.R[3 + c] * dt[1] + cam.R[6 + c] * dt[2];
  }
  return {d_means, d_quats, d_scales};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("project", &project, "3DGS projection (CPU)");
  m.def("rasterize_forward", &rasterize_forward, "tile binning and front-to-back compositing (CPU)");
  m.def("rasterize_backward", &rasterize_backward, "reverse compositing backward (CPU)");
  m.def("project_backward", &project_backward, "projection backward (CPU)");
}
