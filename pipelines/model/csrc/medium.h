// Native CPU kernels of the medium branch: the constants, maths helpers and field lookup every stage shares, and
// the stages' entry points (integrate.cpp, radiance.cpp, lattice.cpp, prior.cpp; field.cpp turns the bound
// tensors into a Field; bindings.cpp exposes the stages to Python; pipelines/model/medium_native.py builds and
// calls them).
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
// The field is bound once: the integrate and radiance stages take its tensors as one list, in the order of
// kFieldTensors below (medium_native.py builds it), plus sigma_unit and water; make_field checks them and
// reads them into a Field. The last three are the options of SPEC §1-2 revised, each an empty tensor where
// the field has the option off: fog's veil ratio κ (σ_B = κ σ_D), the phase mixture's (w, g)
// (f_p = (1 − w) f_SGGX + w f_HG(g), cos θ = −ω_i·ω_o) and the light's path length ℓ (τ_l = exp(−σ_D ℓ)).
// With every option off each stage computes the very expressions it computed before they existed.
//
// Float32 throughout, as the twin in float32; sums over a ray are sequential like torch.cumsum. Compiled with
// the rasterizer's flags (-O3 -fopenmp -ffp-contract=off, -march where the CPU has it).

#pragma once

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/full.h>
#include <ATen/ops/zeros_like.h>
#include <c10/util/Exception.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

#include <omp.h>

namespace sm {

constexpr float kPi = 3.14159265358979323846f;
constexpr float kUnitEps2 = 1e-24f;  // medium._unit: eps = 1e-12, squared
constexpr float kProjAreaFloor = 1e-20f;  // sggx_phase: clamp_min on σ(ω_i)²
constexpr float kDegenerate = 1e-12f;  // sggx_phase: |ω_i + ω_o|² below this has no half vector
constexpr float kHeightLogMax = 8.0f;  // medium.HEIGHT_LOG_MAX

// The field's tensors, in the order of the list the integrate and radiance stages take (medium_native.py's
// _field_tensors builds it): raw grid [X, Y, Z, C], log σ scales, height rate, ambient, sun radiance, unit sun
// direction, box centre, box half size, up; veil ratio [3], phase mixture (w, g) [2], light path [1] (or empty).
constexpr const char* kFieldTensors[] = {"grid", "scale",  "height_rate", "ambient", "sun",   "sun_dir",
                                         "center", "half", "up", "veil_ratio", "phase", "light_path"};
constexpr int kNumFieldTensors = 12;

// Where each global's gradient sits in the stages' per-thread sums (and the order they return them in).
enum GlobalSlot : int {
  kGScale = 0,       // 6 log σ scales (fog uses 3)
  kGHeight = 6,      // height rate
  kGAmbient = 7,     // 3
  kGSun = 10,        // 3
  kGSunDir = 13,     // 3
  kGVeil = 16,       // 3, κ
  kGPhase = 19,      // 2, (w, g)
  kGLight = 21,      // 1, ℓ
  kNumGlobals = 22,
};

inline void check_f32(const at::Tensor& t, const char* name) {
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
  bool veil;  // fog: σ_B = κ σ_D
  float veil_ratio[3];
  bool mixture;  // f_p = (1 − w) f_SGGX + w f_HG(g)
  float mix_w, mix_g;
  bool light;  // E τ_l, τ_l = exp(−σ_D ℓ)
  float light_path;
  bool two_transmittances() const { return water || veil; }  // τ_D and τ_B differ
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

// The phase f_p(ω_l → ω_o) of the field: SGGX, or its mixture with Henyey–Greenstein (medium.inscatter).
struct Scatter {
  Phase ph;          // the SGGX part
  float cos, u, hg;  // cos θ = −ω_i·ω_o, u = 1 + g² − 2 g cos θ, f_HG (mixture only)
  float value;       // f_p
};

inline void scatter_forward(const Field& f, const float* log_scales, const float* quat, const float* omega_out,
                            Scatter& sc) {
  phase_forward(log_scales, quat, f.sun_dir, omega_out, sc.ph);
  sc.value = sc.ph.value;
  if (f.mixture) {
    const float g = f.mix_g, w = f.mix_w;
    sc.cos = -dot3(omega_out, f.sun_dir);  // the light travels along −ω_i and leaves toward ω_o
    sc.u = 1.0f + g * g - 2.0f * g * sc.cos;
    sc.hg = (1.0f - g * g) / (4.0f * kPi * (sc.u * std::sqrt(sc.u)));
    sc.value = (1.0f - w) * sc.ph.value + w * sc.hg;
  }
}

// Adds the gradients of g · f_p to g_log_scales [3], g_quat [4], g_omega_in [3] and g_phase [2] (w, g).
inline void scatter_backward(const Field& f, const Scatter& sc, const float* quat, const float* omega_out, float g,
                             float* g_log_scales, float* g_quat, float* g_omega_in, double* g_phase) {
  float g_sggx = g;
  if (f.mixture) {
    const float w = f.mix_w, gg = f.mix_g;
    g_sggx = g * (1.0f - w);
    g_phase[0] += g * (sc.hg - sc.ph.value);
    const float g_hg = g * w;
    const float u15 = sc.u * std::sqrt(sc.u), u25 = u15 * sc.u;
    // f_HG = (1 − g²) / (4π u^{3/2}), u = 1 + g² − 2 g c
    const float d_g = (-2.0f * gg / u15 - 3.0f * (1.0f - gg * gg) * (gg - sc.cos) / u25) / (4.0f * kPi);
    const float d_cos = 3.0f * gg * (1.0f - gg * gg) / (4.0f * kPi * u25);
    g_phase[1] += g_hg * d_g;
    for (int a = 0; a < 3; ++a) g_omega_in[a] += -g_hg * d_cos * omega_out[a];  // c = −ω_i·ω_o
  }
  phase_backward(sc.ph, quat, f.sun_dir, g_sggx, g_log_scales, g_quat, g_omega_in);
}

constexpr int kMaxChannels = 16;

// One interval's field: the raw channels gathered, decoded, and the in-scattered radiance toward ω_o.
struct Sample {
  Corners c;
  float raw[kMaxChannels];
  float height_term, height;
  bool clamped;
  float sigma_d[3], sigma_b[3], albedo[3], radiance[3];
  float light[3];  // τ_l (1 without the option)
  Scatter sc;
};

// L_s = ρ (L_amb + E τ_l f_p) of a sample toward the direction its Scatter was evaluated for.
inline void inscatter_forward(const Field& f, const Sample& s, const Scatter& sc, float* radiance) {
  for (int a = 0; a < 3; ++a) {
    float sun = f.sun[a] * sc.value;
    if (f.light) sun = sun * s.light[a];
    radiance[a] = s.albedo[a] * (f.ambient[a] + sun);
  }
}

// The adjoint of inscatter_forward given g_l [3]: adds to the raw albedo and SGGX channels (g_raw, whose σ
// channels are left to the caller), to the globals (g_glob, GlobalSlot) and, with τ_l, to g_sigma_d [3] (the
// direct extinction's gradient through τ_l, for the caller's decode adjoint).
inline void inscatter_backward(const Field& f, const Sample& s, const Scatter& sc, const float* omega_out,
                               const float* g_l, int off, float* g_raw, double* g_glob, float* g_sigma_d) {
  float g_phase = 0.0f;
  for (int a = 0; a < 3; ++a) {
    const float tl = f.light ? s.light[a] : 1.0f;
    float sun = f.sun[a] * sc.value;
    if (f.light) sun = sun * tl;
    const float g_rho = g_l[a] * (f.ambient[a] + sun);
    g_raw[off + a] += g_rho * s.albedo[a] * (1.0f - s.albedo[a]);
    g_glob[kGAmbient + a] += g_l[a] * s.albedo[a];
    if (f.light) {
      g_glob[kGSun + a] += g_l[a] * s.albedo[a] * sc.value * tl;
      const float g_tl = g_l[a] * s.albedo[a] * f.sun[a] * sc.value;
      // τ_l = exp(−σ_D ℓ)
      g_sigma_d[a] += -g_tl * tl * f.light_path;
      g_glob[kGLight] += -g_tl * tl * s.sigma_d[a];
    } else {
      g_glob[kGSun + a] += g_l[a] * s.albedo[a] * sc.value;
    }
  }
  if (f.light) {
    for (int a = 0; a < 3; ++a) g_phase += g_l[a] * s.albedo[a] * f.sun[a] * s.light[a];
  } else {
    g_phase = g_l[0] * s.albedo[0] * f.sun[0] + g_l[1] * s.albedo[1] * f.sun[1] + g_l[2] * s.albedo[2] * f.sun[2];
  }
  float g_omega_in[3] = {0, 0, 0};
  scatter_backward(f, sc, s.raw + off + 6, omega_out, g_phase, g_raw + off + 3, g_raw + off + 6, g_omega_in,
                   g_glob + kGPhase);
  for (int a = 0; a < 3; ++a) g_glob[kGSunDir + a] += g_omega_in[a];
}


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
  } else if (f.veil) {
    for (int a = 0; a < 3; ++a) s.sigma_b[a] = s.sigma_d[a] * f.veil_ratio[a];
  } else {
    for (int a = 0; a < 3; ++a) s.sigma_b[a] = s.sigma_d[a];
  }
  for (int a = 0; a < 3; ++a) s.albedo[a] = 1.0f / (1.0f + std::exp(-s.raw[off + a]));
  for (int a = 0; a < 3; ++a) s.light[a] = f.light ? std::exp(-s.sigma_d[a] * f.light_path) : 1.0f;
  scatter_forward(f, s.raw + off + 3, s.raw + off + 6, omega_out, s.sc);
  inscatter_forward(f, s, s.sc, s.radiance);
}

// The adjoint of the decode's exponentials: a gradient of σ_D (and σ_B) at a sample into the raw σ channels,
// the log σ scales and the height term's sum (each σ = σ_unit exp(raw + scale + h_term): dσ/d· = σ).
inline void sigma_backward(const Field& f, const Sample& s, const float* g_sd, const float* g_sb, float* g_raw,
                           double* g_glob, float& g_height) {
  for (int a = 0; a < 3; ++a) {
    const float v_sd = g_sd[a] * s.sigma_d[a];
    g_raw[a] += v_sd;
    g_glob[kGScale + a] += v_sd;
    g_height += v_sd;
    if (f.water) {
      const float v_sb = g_sb[a] * s.sigma_b[a];
      g_raw[3 + a] += v_sb;
      g_glob[kGScale + 3 + a] += v_sb;
      g_height += v_sb;
    }
  }
}

// The Field of the bound tensors (kFieldTensors, each CPU float32 contiguous), checked (field.cpp).
Field make_field(const std::vector<at::Tensor>& tensors, double sigma_unit, bool water);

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

// The stages' returned gradients: the grid's, then the globals summed in GlobalSlot order as float32 tensors
// (log σ scales [n_sigma], height rate [1], ambient, sun, sun direction [3] each, κ [3], (w, g) [2], ℓ [1]).
inline std::vector<at::Tensor> global_gradients(const at::TensorOptions& opts, const at::Tensor& g_grid,
                                                const double* glob, int n_sigma) {
  auto vec = [&](int slot, int count) {
    auto t = at::empty({count}, opts);
    for (int a = 0; a < count; ++a) t.data_ptr<float>()[a] = static_cast<float>(glob[slot + a]);
    return t;
  };
  return {g_grid,          vec(kGScale, n_sigma), vec(kGHeight, 1), vec(kGAmbient, 3), vec(kGSun, 3),
          vec(kGSunDir, 3), vec(kGVeil, 3),        vec(kGPhase, 2),  vec(kGLight, 1)};
}

}  // namespace sm

// ---- the stages (each in its own file); `field` is the list of kFieldTensors ----

std::vector<at::Tensor> integrate_forward(const std::vector<at::Tensor>& field, double sigma_unit, bool water,
                                          at::Tensor origins, at::Tensor dirs, at::Tensor t_nodes,
                                          int64_t num_threads);

std::vector<at::Tensor> integrate_backward(const std::vector<at::Tensor>& field, double sigma_unit, bool water,
                                           at::Tensor origins, at::Tensor dirs, at::Tensor t_nodes,
                                           at::Tensor g_trans_d, at::Tensor g_trans_b, at::Tensor g_scatter,
                                           int64_t num_threads);

at::Tensor radiance_forward(const std::vector<at::Tensor>& field, double sigma_unit, bool water, at::Tensor points,
                            at::Tensor omega_out, int64_t num_threads);

std::vector<at::Tensor> radiance_backward(const std::vector<at::Tensor>& field, double sigma_unit, bool water,
                                          at::Tensor points, at::Tensor omega_out, at::Tensor g_out,
                                          int64_t num_threads);

at::Tensor trilinear_forward(at::Tensor values, at::Tensor coords, int64_t num_threads);

at::Tensor trilinear_backward(at::Tensor values, at::Tensor coords, at::Tensor grad_out, int64_t num_threads);

std::vector<at::Tensor> total_variation(at::Tensor grid, int64_t num_threads);
