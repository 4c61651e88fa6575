// Native CPU kernels of the medium branch (pipelines/model/medium_native.py builds and binds them).
//
// The maths is the one written in pipelines/model/medium.py, the plain-torch twin these kernels are tested
// against (forward and backward): the field lookup (contraction, trilinear gather of the raw grid, decode),
// the SGGX in-scatter and the midpoint-rule ray integrals of MediumField.integrate, fused into one pass per
// ray; a generic trilinear read (FrustumMedium.read) and the grid's squared-difference total variation
// (losses.medium.total_variation).
//
// integrate_forward   one ray per task (OpenMP, static): K lookups, decoded, in-scattered, accumulated front
//                     to back into τ_D, τ_B and S at the K + 1 nodes.
// integrate_backward  per ray again: the forward's per-interval values recomputed into a thread-local row,
//                     then the reverse scan of the cumulative sums (suffix sums, O(K)), then per interval the
//                     adjoint of decode and of the SGGX phase written out line by line (reverse mode by hand,
//                     each line of `phase_forward` has its adjoint in `phase_backward`), scattered into the
//                     raw grid's gradient with the trilinear weights. Each thread scatters into its own copy
//                     of the gradient (static schedule), summed in thread order afterwards: no atomics, and
//                     the same bits for the same thread count.
// radiance_forward / radiance_backward   L_s at P points toward V directions each (the microflake term).
// trilinear_forward / trilinear_backward   values [D0, D1, D2, C] at P normalised coordinates; the gradient
//                     in the values only (the coordinates are constants where they are used).
// total_variation     the value and its gradient in one pass over the grid.
//
// Float32 throughout, as the twin in float32; sums over a ray are sequential like torch.cumsum. Compiled with
// the rasterizer's flags (-O3 -fopenmp -ffp-contract=off, -march where the CPU has it).

#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include <omp.h>

namespace {

constexpr float kPi = 3.14159265358979323846f;
constexpr float kUnitEps2 = 1e-24f;  // medium._unit: eps = 1e-12, squared
constexpr float kProjAreaFloor = 1e-20f;  // sggx_phase: clamp_min on σ(ω_i)²
constexpr float kDegenerate = 1e-12f;  // sggx_phase: |ω_i + ω_o|² below this has no half vector
constexpr float kHeightLogMax = 8.0f;  // medium.HEIGHT_LOG_MAX

void check_f32(const at::Tensor& t, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(t.scalar_type() == at::kFloat, name, " must be float32");
  TORCH_CHECK(t.is_contiguous(), name, " must be contiguous");
}

inline float dot3(const float* a, const float* b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

inline void cross3(const float* a, const float* b, float* out) {
  out[0] = a[1] * b[2] - a[2] * b[1];
  out[1] = a[2] * b[0] - a[0] * b[2];
  out[2] = a[0] * b[1] - a[1] * b[0];
}

// Trilinear corner indices and weights of normalised coordinates in [-1, 1] (clamped to the grid), as
// medium.trilinear computes them.
struct Corners {
  int64_t index[8];
  float weight[8];
};

inline void corners(const float* coords, const int64_t* dims, Corners& c) {
  int64_t base[3];
  float frac[3];
  for (int a = 0; a < 3; ++a) {
    const float size1 = static_cast<float>(dims[a] - 1);
    float pos = (coords[a] + 1.0f) * 0.5f * size1;
    pos = std::min(std::max(pos, 0.0f), size1);
    const float fl = std::min(std::floor(pos), static_cast<float>(dims[a] - 2));
    base[a] = static_cast<int64_t>(fl);
    frac[a] = pos - fl;
  }
  const int64_t s1 = dims[1] * dims[2], s2 = dims[2];
  const int64_t origin = base[0] * s1 + base[1] * s2 + base[2];
  int k = 0;
  for (int d0 = 0; d0 < 2; ++d0)
    for (int d1 = 0; d1 < 2; ++d1)
      for (int d2 = 0; d2 < 2; ++d2, ++k) {
        c.index[k] = origin + d0 * s1 + d1 * s2 + d2;
        const float w0 = d0 ? frac[0] : 1.0f - frac[0];
        const float w1 = d1 ? frac[1] : 1.0f - frac[1];
        const float w2 = d2 ? frac[2] : 1.0f - frac[2];
        c.weight[k] = w0 * w1 * w2;
      }
}

// Everything that is the same for every sample of a call.
struct Field {
  const float* grid;
  int64_t dims[3];
  int64_t channels;
  bool water;
  float scale[6];  // log σ scales: fog 3, water 6
  float height_rate;
  float ambient[3], sun[3], sun_dir[3];
  float center[3], half[3], up[3];
  float sigma_unit;
};

// Where a world point sits in the grid, and its height term −k h (with whether the clamp held it).
inline void locate(const Field& f, const float* p, Corners& c, float& height_term, bool& clamped, float& height) {
  float y[3];
  for (int a = 0; a < 3; ++a) y[a] = (p[a] - f.center[a]) / f.half[a];
  const float n = std::max(std::max(std::fabs(y[0]), std::fabs(y[1])), std::fabs(y[2]));
  float coords[3];
  for (int a = 0; a < 3; ++a) {
    const float contracted = n > 1.0f ? (2.0f - 1.0f / n) * (y[a] / n) : y[a];
    coords[a] = contracted / 2.0f;
  }
  corners(coords, f.dims, c);
  height = ((p[0] - f.center[0]) * f.up[0] + (p[1] - f.center[1]) * f.up[1] + (p[2] - f.center[2]) * f.up[2]) *
           f.sigma_unit;
  const float raw = -f.height_rate * height;
  clamped = raw < -kHeightLogMax || raw > kHeightLogMax;
  height_term = std::min(std::max(raw, -kHeightLogMax), kHeightLogMax);
}

// Rᵀ v = v + 2 u × (u × v − w v), q = (w, u) unit; m = u × v − w v is kept for the backward.
inline void rotate_inverse(const float* q, const float* v, float* out, float* m) {
  const float* u = q + 1;
  float uxv[3];
  cross3(u, v, uxv);
  for (int a = 0; a < 3; ++a) m[a] = uxv[a] - q[0] * v[a];
  float uxm[3];
  cross3(u, m, uxm);
  for (int a = 0; a < 3; ++a) out[a] = v[a] + 2.0f * uxm[a];
}

// Adjoint of rotate_inverse: adds to g_q [4] and g_v [3] given g_out [3].
inline void rotate_inverse_backward(const float* q, const float* v, const float* m, const float* g_out, float* g_q,
                                    float* g_v) {
  const float* u = q + 1;
  float g_m[3], t[3];
  // out = v + 2 u × m
  for (int a = 0; a < 3; ++a) g_v[a] += g_out[a];
  cross3(g_out, u, t);  // g·(u × m) = m·(g × u)
  for (int a = 0; a < 3; ++a) g_m[a] = 2.0f * t[a];
  cross3(m, g_out, t);  // g·(u × m) = u·(m × g)
  for (int a = 0; a < 3; ++a) g_q[1 + a] += 2.0f * t[a];
  // m = u × v − w v
  cross3(v, g_m, t);
  for (int a = 0; a < 3; ++a) g_q[1 + a] += t[a];
  cross3(g_m, u, t);
  for (int a = 0; a < 3; ++a) g_v[a] += t[a] - q[0] * g_m[a];
  g_q[0] -= dot3(v, g_m);
}

// The SGGX phase f_p(ω_i → ω_o | S) of medium.sggx_phase, with what its backward needs.
struct Phase {
  float qn[4], q_inv_norm, q_norm2;
  float s[3];
  float raw_h[3], h_inv_norm, h_norm2, h[3];
  bool degenerate;
  float axis[3];
  float lh[3], mh[3], li[3], mi[3];
  float quad, area2, area, nd, value;
};

inline void phase_forward(const float* log_scales, const float* quat, const float* omega_in, const float* omega_out,
                          Phase& ph) {
  ph.q_norm2 = quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3];
  ph.q_inv_norm = 1.0f / std::sqrt(std::max(ph.q_norm2, kUnitEps2));
  for (int a = 0; a < 4; ++a) ph.qn[a] = quat[a] * ph.q_inv_norm;
  for (int a = 0; a < 3; ++a) ph.s[a] = std::exp(log_scales[a]);
  for (int a = 0; a < 3; ++a) ph.raw_h[a] = omega_in[a] + omega_out[a];
  ph.degenerate = dot3(ph.raw_h, ph.raw_h) < kDegenerate;
  if (ph.degenerate) {  // looking straight into the light: a fixed direction perpendicular to ω_i
    const bool use_x = std::fabs(omega_in[0]) < 0.9f;
    ph.axis[0] = use_x ? 1.0f : 0.0f;
    ph.axis[1] = use_x ? 0.0f : 1.0f;
    ph.axis[2] = 0.0f;
    cross3(omega_in, ph.axis, ph.raw_h);
  }
  ph.h_norm2 = dot3(ph.raw_h, ph.raw_h);
  ph.h_inv_norm = 1.0f / std::sqrt(std::max(ph.h_norm2, kUnitEps2));
  for (int a = 0; a < 3; ++a) ph.h[a] = ph.raw_h[a] * ph.h_inv_norm;
  rotate_inverse(ph.qn, ph.h, ph.lh, ph.mh);
  rotate_inverse(ph.qn, omega_in, ph.li, ph.mi);
  ph.quad = ph.lh[0] * ph.lh[0] / ph.s[0] + ph.lh[1] * ph.lh[1] / ph.s[1] + ph.lh[2] * ph.lh[2] / ph.s[2];
  ph.area2 = ph.li[0] * ph.li[0] * ph.s[0] + ph.li[1] * ph.li[1] * ph.s[1] + ph.li[2] * ph.li[2] * ph.s[2];
  ph.area = std::sqrt(std::max(ph.area2, kProjAreaFloor));
  ph.nd = 1.0f / (kPi * std::sqrt(ph.s[0] * ph.s[1] * ph.s[2]) * ph.quad * ph.quad);
  ph.value = ph.nd / (4.0f * ph.area);
}

// Adds the gradients of g · phase to g_log_scales [3], g_quat [4] and g_omega_in [3].
inline void phase_backward(const Phase& ph, const float* quat, const float* omega_in, float g, float* g_log_scales,
                           float* g_quat, float* g_omega_in) {
  (void)quat;
  const float g_nd = g / (4.0f * ph.area);
  const float g_area = -g * ph.value / ph.area;
  // nd = 1 / (π sqrt(Π s) quad²)
  const float g_quad = -2.0f * ph.nd * g_nd / ph.quad;
  for (int a = 0; a < 3; ++a) g_log_scales[a] += -0.5f * ph.nd * g_nd;
  // area = sqrt(max(area2, floor))
  const float g_area2 = ph.area2 > kProjAreaFloor ? g_area / (2.0f * ph.area) : 0.0f;
  float g_li[3], g_lh[3];
  for (int a = 0; a < 3; ++a) {
    g_li[a] = g_area2 * 2.0f * ph.li[a] * ph.s[a];
    g_lh[a] = g_quad * 2.0f * ph.lh[a] / ph.s[a];
    g_log_scales[a] += g_area2 * ph.li[a] * ph.li[a] * ph.s[a] - g_quad * ph.lh[a] * ph.lh[a] / ph.s[a];
  }
  float g_qn[4] = {0.0f, 0.0f, 0.0f, 0.0f};
  float g_h[3] = {0.0f, 0.0f, 0.0f};
  rotate_inverse_backward(ph.qn, ph.h, ph.mh, g_lh, g_qn, g_h);
  rotate_inverse_backward(ph.qn, omega_in, ph.mi, g_li, g_qn, g_omega_in);
  // h = raw_h / |raw_h| (the floor on |raw_h|² makes it a plain scaling below it)
  float g_raw[3];
  if (ph.h_norm2 > kUnitEps2) {
    const float hg = dot3(ph.h, g_h);
    for (int a = 0; a < 3; ++a) g_raw[a] = ph.h_inv_norm * (g_h[a] - ph.h[a] * hg);
  } else {
    for (int a = 0; a < 3; ++a) g_raw[a] = ph.h_inv_norm * g_h[a];
  }
  if (ph.degenerate) {  // raw_h = ω_i × axis: g·(ω_i × a) = ω_i·(a × g)
    float t[3];
    cross3(ph.axis, g_raw, t);
    for (int a = 0; a < 3; ++a) g_omega_in[a] += t[a];
  } else {
    for (int a = 0; a < 3; ++a) g_omega_in[a] += g_raw[a];
  }
  // qn = q / |q|
  if (ph.q_norm2 > kUnitEps2) {
    float qg = 0.0f;
    for (int a = 0; a < 4; ++a) qg += ph.qn[a] * g_qn[a];
    for (int a = 0; a < 4; ++a) g_quat[a] += ph.q_inv_norm * (g_qn[a] - ph.qn[a] * qg);
  } else {
    for (int a = 0; a < 4; ++a) g_quat[a] += ph.q_inv_norm * g_qn[a];
  }
}

// One interval's field: the raw channels gathered, decoded, and the in-scattered radiance toward ω_o.
struct Sample {
  Corners c;
  float raw[16];
  float height_term, height;
  bool clamped;
  float sigma_d[3], sigma_b[3], albedo[3], radiance[3];
  Phase ph;
};

constexpr int kMaxChannels = 16;

inline void sample_forward(const Field& f, const float* p, const float* omega_out, Sample& s) {
  locate(f, p, s.c, s.height_term, s.clamped, s.height);
  const int64_t ch = f.channels;
  for (int64_t j = 0; j < ch; ++j) s.raw[j] = 0.0f;
  for (int k = 0; k < 8; ++k) {
    const float* row = f.grid + s.c.index[k] * ch;
    const float w = s.c.weight[k];
    for (int64_t j = 0; j < ch; ++j) s.raw[j] += w * row[j];
  }
  for (int a = 0; a < 3; ++a) s.sigma_d[a] = f.sigma_unit * std::exp(s.raw[a] + f.scale[a] + s.height_term);
  int off = 3;
  if (f.water) {
    for (int a = 0; a < 3; ++a) s.sigma_b[a] = f.sigma_unit * std::exp(s.raw[3 + a] + f.scale[3 + a] + s.height_term);
    off = 6;
  } else {
    for (int a = 0; a < 3; ++a) s.sigma_b[a] = s.sigma_d[a];
  }
  for (int a = 0; a < 3; ++a) s.albedo[a] = 1.0f / (1.0f + std::exp(-s.raw[off + a]));
  phase_forward(s.raw + off + 3, s.raw + off + 6, f.sun_dir, omega_out, s.ph);
  for (int a = 0; a < 3; ++a) s.radiance[a] = s.albedo[a] * (f.ambient[a] + f.sun[a] * s.ph.value);
}

Field make_field(const at::Tensor& grid, const at::Tensor& scale, const at::Tensor& height_rate,
                 const at::Tensor& ambient, const at::Tensor& sun, const at::Tensor& sun_dir,
                 const at::Tensor& center, const at::Tensor& half, const at::Tensor& up, double sigma_unit,
                 bool water) {
  for (const auto* t : {&grid, &scale, &height_rate, &ambient, &sun, &sun_dir, &center, &half, &up})
    check_f32(*t, "medium tensor");
  TORCH_CHECK(grid.dim() == 4, "grid must be [X, Y, Z, C]");
  Field f;
  f.grid = grid.data_ptr<float>();
  for (int a = 0; a < 3; ++a) {
    f.dims[a] = grid.size(a);
    TORCH_CHECK(f.dims[a] >= 2, "the medium grid needs at least 2 nodes per axis");
  }
  f.channels = grid.size(3);
  f.water = water;
  const int n_sigma = water ? 6 : 3;
  TORCH_CHECK(f.channels == n_sigma + 10 && f.channels <= kMaxChannels, "unexpected medium channel count");
  TORCH_CHECK(scale.numel() == n_sigma, "log_sigma_scale must have ", n_sigma, " values");
  for (int a = 0; a < n_sigma; ++a) f.scale[a] = scale.data_ptr<float>()[a];
  f.height_rate = height_rate.data_ptr<float>()[0];
  for (int a = 0; a < 3; ++a) {
    f.ambient[a] = ambient.data_ptr<float>()[a];
    f.sun[a] = sun.data_ptr<float>()[a];
    f.sun_dir[a] = sun_dir.data_ptr<float>()[a];
    f.center[a] = center.data_ptr<float>()[a];
    f.half[a] = half.data_ptr<float>()[a];
    f.up[a] = up.data_ptr<float>()[a];
  }
  f.sigma_unit = static_cast<float>(sigma_unit);
  return f;
}

// A gradient the threads of a parallel region scatter into: thread 0 into the output itself, each other thread
// into its own zeroed copy, added to the output in thread order at the end (no atomics; the same bits for the
// same thread count). A region too small to run in parallel zeroes just the output.
class GradParts {
 public:
  GradParts(const at::Tensor& like, int threads) : out_(at::zeros_like(like)), size_(like.numel()), extra_(threads - 1) {}
  float* slot(int tid) {
    if (tid == 0) return out_.data_ptr<float>();
    auto& part = extra_[tid - 1];
    part.assign(size_, 0.0f);
    return part.data();
  }
  at::Tensor finish() {
    float* out = out_.data_ptr<float>();
    for (const auto& part : extra_) {
      if (part.empty()) continue;
      for (int64_t i = 0; i < size_; ++i) out[i] += part[i];
    }
    return out_;
  }

 private:
  at::Tensor out_;
  int64_t size_;
  std::vector<std::vector<float>> extra_;
};

}  // namespace

std::vector<at::Tensor> integrate_forward(at::Tensor grid, at::Tensor scale, at::Tensor height_rate,
                                          at::Tensor ambient, at::Tensor sun, at::Tensor sun_dir, at::Tensor center,
                                          at::Tensor half, at::Tensor up, double sigma_unit, bool water,
                                          at::Tensor origins, at::Tensor dirs, at::Tensor t_nodes,
                                          int64_t num_threads) {
  const Field f = make_field(grid, scale, height_rate, ambient, sun, sun_dir, center, half, up, sigma_unit, water);
  check_f32(origins, "origins");
  check_f32(dirs, "dirs");
  check_f32(t_nodes, "t_nodes");
  const int64_t rays = t_nodes.size(0), nodes = t_nodes.size(1);
  TORCH_CHECK(nodes >= 1 && origins.size(0) == rays && dirs.size(0) == rays, "rays disagree in number");
  auto trans_d = at::empty({rays, nodes, 3}, grid.options());
  auto trans_b = at::empty({rays, nodes, 3}, grid.options());
  auto scatter = at::empty({rays, nodes, 3}, grid.options());
  const float* po = origins.data_ptr<float>();
  const float* pd = dirs.data_ptr<float>();
  const float* pt = t_nodes.data_ptr<float>();
  float* out_d = trans_d.data_ptr<float>();
  float* out_b = trans_b.data_ptr<float>();
  float* out_s = scatter.data_ptr<float>();

#pragma omp parallel for schedule(static) num_threads(num_threads) if (rays * nodes >= 2048)
  for (int64_t r = 0; r < rays; ++r) {
    const float* o = po + 3 * r;
    const float* d = pd + 3 * r;
    const float* t = pt + r * nodes;
    const float omega_out[3] = {-d[0], -d[1], -d[2]};
    float od[3] = {0, 0, 0}, ob[3] = {0, 0, 0}, sc[3] = {0, 0, 0};
    float* rd = out_d + r * nodes * 3;
    float* rb = out_b + r * nodes * 3;
    float* rs = out_s + r * nodes * 3;
    for (int a = 0; a < 3; ++a) rd[a] = rb[a] = 1.0f, rs[a] = 0.0f;
    Sample s;
    for (int64_t k = 0; k + 1 < nodes; ++k) {
      const float mid = 0.5f * (t[k + 1] + t[k]);
      const float delta = t[k + 1] - t[k];
      const float p[3] = {o[0] + mid * d[0], o[1] + mid * d[1], o[2] + mid * d[2]};
      sample_forward(f, p, omega_out, s);
      for (int a = 0; a < 3; ++a) {
        const float tb = rb[3 * k + a];
        sc[a] += tb * (-std::expm1(-s.sigma_b[a] * delta)) * s.radiance[a];
        ob[a] += s.sigma_b[a] * delta;
        od[a] += s.sigma_d[a] * delta;
        rb[3 * (k + 1) + a] = std::exp(-ob[a]);
        rd[3 * (k + 1) + a] = water ? std::exp(-od[a]) : rb[3 * (k + 1) + a];
        rs[3 * (k + 1) + a] = sc[a];
      }
    }
  }
  return {trans_d, trans_b, scatter};
}

// Gradients of the raw grid, the log σ scales, the height rate, the ambient and sun radiance and the unit
// sun direction, given the gradients of τ_D, τ_B and S at every node.
std::vector<at::Tensor> integrate_backward(at::Tensor grid, at::Tensor scale, at::Tensor height_rate,
                                           at::Tensor ambient, at::Tensor sun, at::Tensor sun_dir, at::Tensor center,
                                           at::Tensor half, at::Tensor up, double sigma_unit, bool water,
                                           at::Tensor origins, at::Tensor dirs, at::Tensor t_nodes,
                                           at::Tensor g_trans_d, at::Tensor g_trans_b, at::Tensor g_scatter,
                                           int64_t num_threads) {
  const Field f = make_field(grid, scale, height_rate, ambient, sun, sun_dir, center, half, up, sigma_unit, water);
  for (const auto* t : {&origins, &dirs, &t_nodes, &g_trans_d, &g_trans_b, &g_scatter}) check_f32(*t, "ray tensor");
  const int64_t rays = t_nodes.size(0), nodes = t_nodes.size(1), ch = f.channels;
  const int n_sigma = water ? 6 : 3;
  const int off = n_sigma;
  const float* po = origins.data_ptr<float>();
  const float* pd = dirs.data_ptr<float>();
  const float* pt = t_nodes.data_ptr<float>();
  const float* gd_all = g_trans_d.data_ptr<float>();
  const float* gb_all = g_trans_b.data_ptr<float>();
  const float* gs_all = g_scatter.data_ptr<float>();
  const bool parallel = rays * nodes >= 2048;
  const int threads = parallel ? static_cast<int>(std::max<int64_t>(num_threads, 1)) : 1;
  // per thread: the grid's gradient, then 6 scales, height rate, ambient 3, sun 3, sun direction 3
  constexpr int kGlobals = 16;
  GradParts grid_parts(grid, threads);
  std::vector<std::vector<double>> global_parts(threads, std::vector<double>(kGlobals, 0.0));

#pragma omp parallel num_threads(threads) if (parallel)
  {
    const int tid = omp_get_thread_num();
    float* g_grid = grid_parts.slot(tid);
    std::vector<double>& g_glob = global_parts[tid];
    std::vector<float> row_sb, row_sd, row_l, row_e, row_tb, row_td, row_delta;
    std::vector<Sample> samples;  // the forward's intervals of the ray, kept for their adjoints
#pragma omp for schedule(static)
    for (int64_t r = 0; r < rays; ++r) {
      const int64_t kk = nodes - 1;
      if (kk <= 0) continue;
      const float* o = po + 3 * r;
      const float* d = pd + 3 * r;
      const float* t = pt + r * nodes;
      const float* gd = gd_all + r * nodes * 3;
      const float* gb = gb_all + r * nodes * 3;
      const float* gs = gs_all + r * nodes * 3;
      const float omega_out[3] = {-d[0], -d[1], -d[2]};
      row_sb.resize(kk * 3), row_sd.resize(kk * 3), row_l.resize(kk * 3), row_e.resize(kk * 3);
      row_tb.resize(nodes * 3), row_td.resize(nodes * 3), row_delta.resize(kk);
      samples.resize(kk);
      // forward again: the per-interval values and the transmittances at the nodes
      float od[3] = {0, 0, 0}, ob[3] = {0, 0, 0};
      for (int a = 0; a < 3; ++a) row_tb[a] = row_td[a] = 1.0f;
      for (int64_t k = 0; k < kk; ++k) {
        const float mid = 0.5f * (t[k + 1] + t[k]);
        const float delta = t[k + 1] - t[k];
        row_delta[k] = delta;
        const float p[3] = {o[0] + mid * d[0], o[1] + mid * d[1], o[2] + mid * d[2]};
        Sample& s = samples[k];
        sample_forward(f, p, omega_out, s);
        for (int a = 0; a < 3; ++a) {
          row_sb[3 * k + a] = s.sigma_b[a];
          row_sd[3 * k + a] = s.sigma_d[a];
          row_l[3 * k + a] = s.radiance[a];
          row_e[3 * k + a] = -std::expm1(-s.sigma_b[a] * delta);
          ob[a] += s.sigma_b[a] * delta;
          od[a] += s.sigma_d[a] * delta;
          row_tb[3 * (k + 1) + a] = std::exp(-ob[a]);
          row_td[3 * (k + 1) + a] = water ? std::exp(-od[a]) : row_tb[3 * (k + 1) + a];
        }
      }
      // reverse scan: g_inc_k = Σ_{j>k} gS_j; g_σ_j += Δ_j Σ_{k>j} g_O_k with g_O_k = −T_k g_T_k (total)
      // row_sb / row_sd are overwritten by the gradients of σ_B / σ_D, row_l by that of L
      float suffix_s[3] = {0, 0, 0}, suffix_ob[3] = {0, 0, 0}, suffix_od[3] = {0, 0, 0};
      for (int64_t k = kk; k >= 0; --k) {
        for (int a = 0; a < 3; ++a) {
          // node k: its transmittance's total gradient (direct, plus the increment it weights)
          float g_tb = gb[3 * k + a] + (water ? 0.0f : gd[3 * k + a]);
          float g_sigma_b = 0.0f;
          if (k < kk) {
            suffix_s[a] += gs[3 * (k + 1) + a];
            const float g_inc = suffix_s[a];
            const float e = row_e[3 * k + a], l = row_l[3 * k + a], tb = row_tb[3 * k + a];
            g_tb += g_inc * e * l;
            const float delta = row_delta[k];
            // e = 1 − exp(−σ_B Δ)
            g_sigma_b = g_inc * tb * l * delta * std::exp(-row_sb[3 * k + a] * delta);
            row_l[3 * k + a] = g_inc * tb * e;  // g_L
            // σ_B,k enters every O_j with j > k
            g_sigma_b += delta * suffix_ob[a];
            float g_sigma_d = water ? delta * suffix_od[a] : 0.0f;
            row_sb[3 * k + a] = g_sigma_b;
            row_sd[3 * k + a] = g_sigma_d;
          }
          suffix_ob[a] += -row_tb[3 * k + a] * g_tb;
          if (water) suffix_od[a] += -row_td[3 * k + a] * gd[3 * k + a];
        }
      }
      // per interval: decode and phase backward, scattered into the grid with the trilinear weights
      for (int64_t k = 0; k < kk; ++k) {
        const Sample& s = samples[k];
        float g_raw[kMaxChannels] = {0};
        float g_height = 0.0f;
        for (int a = 0; a < 3; ++a) {
          const float g_l = row_l[3 * k + a];
          // σ_D (and, for fog, σ_B, the same numbers)
          const float g_sd = water ? row_sd[3 * k + a] : row_sb[3 * k + a];
          const float v_sd = g_sd * s.sigma_d[a];
          g_raw[a] += v_sd;
          g_glob[a] += v_sd;
          g_height += v_sd;
          if (water) {
            const float v_sb = row_sb[3 * k + a] * s.sigma_b[a];
            g_raw[3 + a] += v_sb;
            g_glob[3 + a] += v_sb;
            g_height += v_sb;
          }
          // L = ρ (L_amb + E f_p)
          const float g_rho = g_l * (f.ambient[a] + f.sun[a] * s.ph.value);
          g_raw[off + a] += g_rho * s.albedo[a] * (1.0f - s.albedo[a]);
          g_glob[7 + a] += g_l * s.albedo[a];
          g_glob[10 + a] += g_l * s.albedo[a] * s.ph.value;
        }
        const float g_phase = row_l[3 * k] * s.albedo[0] * f.sun[0] + row_l[3 * k + 1] * s.albedo[1] * f.sun[1] +
                              row_l[3 * k + 2] * s.albedo[2] * f.sun[2];
        float g_omega_in[3] = {0, 0, 0};
        phase_backward(s.ph, s.raw + off + 6, f.sun_dir, g_phase, g_raw + off + 3, g_raw + off + 6, g_omega_in);
        for (int a = 0; a < 3; ++a) g_glob[13 + a] += g_omega_in[a];
        if (!s.clamped) g_glob[6] += g_height * (-s.height);
        for (int c = 0; c < 8; ++c) {
          float* row = g_grid + s.c.index[c] * ch;
          const float w = s.c.weight[c];
          for (int64_t j = 0; j < ch; ++j) row[j] += w * g_raw[j];
        }
      }
    }
  }
  auto g_grid = grid_parts.finish();
  double glob[kGlobals] = {0};
  for (int tid = 0; tid < threads; ++tid)
    for (int j = 0; j < kGlobals; ++j) glob[j] += global_parts[tid][j];
  auto opts = grid.options();
  auto g_scale = at::empty({n_sigma}, opts);
  for (int a = 0; a < n_sigma; ++a) g_scale.data_ptr<float>()[a] = static_cast<float>(glob[a]);
  auto g_height = at::full({1}, static_cast<float>(glob[6]), opts);
  auto g_ambient = at::empty({3}, opts), g_sun = at::empty({3}, opts), g_dir = at::empty({3}, opts);
  for (int a = 0; a < 3; ++a) {
    g_ambient.data_ptr<float>()[a] = static_cast<float>(glob[7 + a]);
    g_sun.data_ptr<float>()[a] = static_cast<float>(glob[10 + a]);
    g_dir.data_ptr<float>()[a] = static_cast<float>(glob[13 + a]);
  }
  return {g_grid, g_scale, g_height, g_ambient, g_sun, g_dir};
}

// In-scattered radiance L_s(x, ω_o) = ρ (L_amb + E f_p(ω_l → ω_o | S)) at P points toward V directions each
// (MediumField.inscatter after query; the microflake term's P × V evaluations): [P, 3], [P, V, 3] -> [P, V, 3].
at::Tensor radiance_forward(at::Tensor grid, at::Tensor scale, at::Tensor height_rate, at::Tensor ambient,
                            at::Tensor sun, at::Tensor sun_dir, at::Tensor center, at::Tensor half, at::Tensor up,
                            double sigma_unit, bool water, at::Tensor points, at::Tensor omega_out,
                            int64_t num_threads) {
  const Field f = make_field(grid, scale, height_rate, ambient, sun, sun_dir, center, half, up, sigma_unit, water);
  check_f32(points, "points");
  check_f32(omega_out, "omega_out");
  const int64_t n = points.size(0), views = omega_out.size(1);
  TORCH_CHECK(omega_out.size(0) == n && omega_out.size(2) == 3, "omega_out must be [P, V, 3]");
  auto out = at::empty({n, views, 3}, grid.options());
  const float* pp = points.data_ptr<float>();
  const float* pw = omega_out.data_ptr<float>();
  float* po = out.data_ptr<float>();
#pragma omp parallel for schedule(static) num_threads(num_threads) if (n * views >= 4096)
  for (int64_t i = 0; i < n; ++i) {
    Sample s;
    sample_forward(f, pp + 3 * i, pw + 3 * i * views, s);  // view 0 (the others below)
    const int off = water ? 6 : 3;
    for (int64_t v = 0; v < views; ++v) {
      Phase ph;
      phase_forward(s.raw + off + 3, s.raw + off + 6, f.sun_dir, pw + 3 * (i * views + v), ph);
      for (int a = 0; a < 3; ++a) po[3 * (i * views + v) + a] = s.albedo[a] * (f.ambient[a] + f.sun[a] * ph.value);
    }
  }
  return out;
}

// Gradients of the raw grid, ambient, sun radiance and unit sun direction (the log σ scales and the height
// rate do not enter the radiance) given that of radiance_forward's output.
std::vector<at::Tensor> radiance_backward(at::Tensor grid, at::Tensor scale, at::Tensor height_rate,
                                          at::Tensor ambient, at::Tensor sun, at::Tensor sun_dir, at::Tensor center,
                                          at::Tensor half, at::Tensor up, double sigma_unit, bool water,
                                          at::Tensor points, at::Tensor omega_out, at::Tensor g_out,
                                          int64_t num_threads) {
  const Field f = make_field(grid, scale, height_rate, ambient, sun, sun_dir, center, half, up, sigma_unit, water);
  check_f32(points, "points");
  check_f32(omega_out, "omega_out");
  check_f32(g_out, "g_out");
  const int64_t n = points.size(0), views = omega_out.size(1), ch = f.channels;
  const bool parallel = n * views >= 4096;
  const int threads = parallel ? static_cast<int>(std::max<int64_t>(num_threads, 1)) : 1;
  GradParts grid_parts(grid, threads);
  std::vector<std::vector<double>> global_parts(threads, std::vector<double>(9, 0.0));  // ambient, sun, dir
  const float* pp = points.data_ptr<float>();
  const float* pw = omega_out.data_ptr<float>();
  const float* pg = g_out.data_ptr<float>();
  const int off = water ? 6 : 3;
#pragma omp parallel num_threads(threads) if (parallel)
  {
    const int tid = omp_get_thread_num();
    float* g_grid = grid_parts.slot(tid);
    std::vector<double>& g_glob = global_parts[tid];
#pragma omp for schedule(static)
    for (int64_t i = 0; i < n; ++i) {
      Sample s;
      sample_forward(f, pp + 3 * i, pw + 3 * i * views, s);
      float g_raw[kMaxChannels] = {0};
      for (int64_t v = 0; v < views; ++v) {
        Phase ph;
        phase_forward(s.raw + off + 3, s.raw + off + 6, f.sun_dir, pw + 3 * (i * views + v), ph);
        const float* g = pg + 3 * (i * views + v);
        float g_phase = 0.0f;
        for (int a = 0; a < 3; ++a) {
          const float g_rho = g[a] * (f.ambient[a] + f.sun[a] * ph.value);
          g_raw[off + a] += g_rho * s.albedo[a] * (1.0f - s.albedo[a]);
          g_glob[a] += g[a] * s.albedo[a];
          g_glob[3 + a] += g[a] * s.albedo[a] * ph.value;
          g_phase += g[a] * s.albedo[a] * f.sun[a];
        }
        float g_omega_in[3] = {0, 0, 0};
        phase_backward(ph, s.raw + off + 6, f.sun_dir, g_phase, g_raw + off + 3, g_raw + off + 6, g_omega_in);
        for (int a = 0; a < 3; ++a) g_glob[6 + a] += g_omega_in[a];
      }
      for (int c = 0; c < 8; ++c) {
        float* row = g_grid + s.c.index[c] * ch;
        const float w = s.c.weight[c];
        for (int64_t j = 0; j < ch; ++j) row[j] += w * g_raw[j];
      }
    }
  }
  auto g_grid = grid_parts.finish();
  double glob[9] = {0};
  for (const auto& part : global_parts)
    for (int j = 0; j < 9; ++j) glob[j] += part[j];
  auto opts = grid.options();
  auto g_ambient = at::empty({3}, opts), g_sun = at::empty({3}, opts), g_dir = at::empty({3}, opts);
  for (int a = 0; a < 3; ++a) {
    g_ambient.data_ptr<float>()[a] = static_cast<float>(glob[a]);
    g_sun.data_ptr<float>()[a] = static_cast<float>(glob[3 + a]);
    g_dir.data_ptr<float>()[a] = static_cast<float>(glob[6 + a]);
  }
  return {g_grid, g_ambient, g_sun, g_dir};
}

at::Tensor trilinear_forward(at::Tensor values, at::Tensor coords, int64_t num_threads) {
  check_f32(values, "values");
  check_f32(coords, "coords");
  TORCH_CHECK(values.dim() == 4 && coords.dim() == 2 && coords.size(1) == 3, "values [D0, D1, D2, C], coords [P, 3]");
  const int64_t dims[3] = {values.size(0), values.size(1), values.size(2)};
  TORCH_CHECK(dims[0] >= 2 && dims[1] >= 2 && dims[2] >= 2, "trilinear needs at least 2 nodes per axis");
  const int64_t ch = values.size(3), n = coords.size(0);
  auto out = at::empty({n, ch}, values.options());
  const float* pv = values.data_ptr<float>();
  const float* pc = coords.data_ptr<float>();
  float* po = out.data_ptr<float>();
#pragma omp parallel for schedule(static) num_threads(num_threads) if (n * ch >= 16384)
  for (int64_t i = 0; i < n; ++i) {
    Corners c;
    corners(pc + 3 * i, dims, c);
    float* dst = po + i * ch;
    for (int64_t j = 0; j < ch; ++j) dst[j] = 0.0f;
    for (int k = 0; k < 8; ++k) {
      const float* row = pv + c.index[k] * ch;
      for (int64_t j = 0; j < ch; ++j) dst[j] += c.weight[k] * row[j];
    }
  }
  return out;
}

at::Tensor trilinear_backward(at::Tensor values, at::Tensor coords, at::Tensor grad_out, int64_t num_threads) {
  check_f32(values, "values");
  check_f32(coords, "coords");
  check_f32(grad_out, "grad_out");
  const int64_t dims[3] = {values.size(0), values.size(1), values.size(2)};
  const int64_t ch = values.size(3), n = coords.size(0);
  const bool parallel = n * ch >= 16384;
  const int threads = parallel ? static_cast<int>(std::max<int64_t>(num_threads, 1)) : 1;
  GradParts parts(values, threads);
  const float* pc = coords.data_ptr<float>();
  const float* pg = grad_out.data_ptr<float>();
#pragma omp parallel num_threads(threads) if (parallel)
  {
    float* part = parts.slot(omp_get_thread_num());
#pragma omp for schedule(static)
    for (int64_t i = 0; i < n; ++i) {
      Corners c;
      corners(pc + 3 * i, dims, c);
      const float* src = pg + i * ch;
      for (int k = 0; k < 8; ++k) {
        float* row = part + c.index[k] * ch;
        for (int64_t j = 0; j < ch; ++j) row[j] += c.weight[k] * src[j];
      }
    }
  }
  return parts.finish();
}

// (TV, dTV/dgrid) of a channels-last grid [X, Y, Z, C]: Σ over the axes of the mean squared difference of
// neighbours along that axis (losses.medium.total_variation). One pass, each node gathering its own gradient
// 2/n_a ((g_i − g_prev) − (g_next − g_i)) per axis (so the pass runs in parallel over x with no two threads
// writing the same node), and summing the squares of its forward differences.
std::vector<at::Tensor> total_variation(at::Tensor grid, int64_t num_threads) {
  check_f32(grid, "grid");
  TORCH_CHECK(grid.dim() == 4, "grid must be [X, Y, Z, C]");
  const int64_t nx = grid.size(0), ny = grid.size(1), nz = grid.size(2), ch = grid.size(3);
  TORCH_CHECK(nx >= 2 && ny >= 2 && nz >= 2, "total variation needs at least 2 nodes per axis");
  const int64_t numel = grid.numel();
  const int64_t stride[3] = {ny * nz * ch, nz * ch, ch};
  const int64_t extent[3] = {nx, ny, nz};
  float inv[3];
  for (int a = 0; a < 3; ++a) inv[a] = 2.0f / static_cast<float>((extent[a] - 1) * (numel / extent[a]));
  auto grad = at::empty_like(grid);
  const float* g = grid.data_ptr<float>();
  float* dg = grad.data_ptr<float>();
  double sums[3] = {0.0, 0.0, 0.0};
  double s0 = 0.0, s1 = 0.0, s2 = 0.0;
#pragma omp parallel for schedule(static) num_threads(num_threads) reduction(+ : s0, s1, s2) if (numel >= 65536)
  for (int64_t x = 0; x < nx; ++x) {
    for (int64_t y = 0; y < ny; ++y) {
      // one (x, y) row of Z·C contiguous floats; each axis's neighbours are contiguous rows too
      const int64_t base = x * stride[0] + y * stride[1], len = nz * ch;
      const float* gi = g + base;
      float* out = dg + base;
      const float* gn[3] = {x + 1 < nx ? gi + stride[0] : nullptr, y + 1 < ny ? gi + stride[1] : nullptr, gi + ch};
      const float* gp[3] = {x > 0 ? gi - stride[0] : nullptr, y > 0 ? gi - stride[1] : nullptr, gi - ch};
      const int64_t n_len[3] = {len, len, len - ch};  // along z the last node has no next ...
      const int64_t p_from[3] = {0, 0, ch};  // ... and the first no previous
      float acc[3] = {0.0f, 0.0f, 0.0f};  // at most Z·C squares in float per row, then double
      for (int64_t j = 0; j < len; ++j) out[j] = 0.0f;
      for (int a = 0; a < 3; ++a) {
        const float w = inv[a];
        if (gn[a] != nullptr) {
          const float* next = gn[a];
          float sq = 0.0f;
#pragma omp simd reduction(+ : sq)
          for (int64_t j = 0; j < n_len[a]; ++j) {
            const float diff = next[j] - gi[j];
            sq += diff * diff;
            out[j] -= w * diff;
          }
          acc[a] += sq;
        }
        if (gp[a] != nullptr) {
          const float* prev = gp[a];
#pragma omp simd
          for (int64_t j = p_from[a]; j < len; ++j) out[j] += w * (gi[j] - prev[j]);
        }
      }
      s0 += acc[0];
      s1 += acc[1];
      s2 += acc[2];
    }
  }
  sums[0] = s0, sums[1] = s1, sums[2] = s2;
  double total = 0.0;
  for (int a = 0; a < 3; ++a) total += sums[a] / static_cast<double>((extent[a] - 1) * (numel / extent[a]));
  return {at::full({}, static_cast<float>(total), grid.options()), grad};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("integrate_forward", &integrate_forward, "medium ray integrals, fused lookup + in-scatter (CPU)");
  m.def("integrate_backward", &integrate_backward, "their backward (CPU)");
  m.def("radiance_forward", &radiance_forward, "in-scattered radiance at points toward several directions (CPU)");
  m.def("radiance_backward", &radiance_backward, "its backward (CPU)");
  m.def("trilinear_forward", &trilinear_forward, "trilinear read of a channels-last grid (CPU)");
  m.def("trilinear_backward", &trilinear_backward, "its backward in the grid values (CPU)");
  m.def("total_variation", &total_variation, "squared-difference total variation and its gradient (CPU)");
}
