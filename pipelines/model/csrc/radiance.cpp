// The in-scattered radiance toward several directions per point (the microflake term), and its backward.

#include "medium.h"

using namespace sm;

// In-scattered radiance L_s(x, ω_o) = ρ (L_amb + E τ_l f_p(ω_l → ω_o | S)) at P points toward V directions each
// (MediumField.inscatter after query; the microflake term's P × V evaluations): [P, 3], [P, V, 3] -> [P, V, 3].
at::Tensor radiance_forward(const std::vector<at::Tensor>& field, double sigma_unit, bool water, at::Tensor points,
                            at::Tensor omega_out, int64_t num_threads) {
  const Field f = make_field(field, sigma_unit, water);
  const at::Tensor& grid = field[0];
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
      Scatter sc;
      scatter_forward(f, s.raw + off + 3, s.raw + off + 6, pw + 3 * (i * views + v), sc);
      inscatter_forward(f, s, sc, po + 3 * (i * views + v));
    }
  }
  return out;
}

// Gradients of radiance_forward's output, in integrate_backward's order: the raw grid, the log σ scales and the
// height rate (through τ_l only: zeros without it), ambient, sun radiance, unit sun direction, κ (never enters:
// zeros), (w, g) and ℓ.
std::vector<at::Tensor> radiance_backward(const std::vector<at::Tensor>& field, double sigma_unit, bool water,
                                          at::Tensor points, at::Tensor omega_out, at::Tensor g_out,
                                          int64_t num_threads) {
  const Field f = make_field(field, sigma_unit, water);
  const at::Tensor& grid = field[0];
  check_f32(points, "points");
  check_f32(omega_out, "omega_out");
  check_f32(g_out, "g_out");
  const int64_t n = points.size(0), views = omega_out.size(1), ch = f.channels;
  const bool parallel = n * views >= 4096;
  const int threads = parallel ? static_cast<int>(std::max<int64_t>(num_threads, 1)) : 1;
  GradParts grid_parts(grid, threads);
  std::vector<std::vector<double>> global_parts(threads, std::vector<double>(kNumGlobals, 0.0));
  const float* pp = points.data_ptr<float>();
  const float* pw = omega_out.data_ptr<float>();
  const float* pg = g_out.data_ptr<float>();
  const int off = water ? 6 : 3;
  const int n_sigma = water ? 6 : 3;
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
      float g_sd[3] = {0, 0, 0};
      for (int64_t v = 0; v < views; ++v) {
        Scatter sc;
        const float* omega = pw + 3 * (i * views + v);
        scatter_forward(f, s.raw + off + 3, s.raw + off + 6, omega, sc);
        inscatter_backward(f, s, sc, omega, pg + 3 * (i * views + v), off, g_raw, g_glob.data(), g_sd);
      }
      if (f.light) {  // σ_D enters through τ_l alone
        const float g_sb[3] = {0, 0, 0};
        float g_height = 0.0f;
        sigma_backward(f, s, g_sd, g_sb, g_raw, g_glob.data(), g_height);
        if (!s.clamped) g_glob[kGHeight] += g_height * (-s.height);
      }
      for (int c = 0; c < 8; ++c) {
        float* row = g_grid + s.c.index[c] * ch;
        const float w = s.c.weight[c];
        for (int64_t j = 0; j < ch; ++j) row[j] += w * g_raw[j];
      }
    }
  }
  auto g_grid = grid_parts.finish();
  double glob[kNumGlobals] = {0};
  for (const auto& part : global_parts)
    for (int j = 0; j < kNumGlobals; ++j) glob[j] += part[j];
  return global_gradients(grid.options(), g_grid, glob, n_sigma);
}
