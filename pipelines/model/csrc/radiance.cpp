// The in-scattered radiance toward several directions per point (the microflake term), and its backward.

#include "medium.h"

using namespace sm;

// In-scattered radiance L_s(x, ω_o) = ρ (L_amb + E f_p(ω_l → ω_o | S)) at P points toward V directions each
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
      Phase ph;
      phase_forward(s.raw + off + 3, s.raw + off + 6, f.sun_dir, pw + 3 * (i * views + v), ph);
      for (int a = 0; a < 3; ++a) po[3 * (i * views + v) + a] = s.albedo[a] * (f.ambient[a] + f.sun[a] * ph.value);
    }
  }
  return out;
}

// Gradients of the raw grid, ambient, sun radiance and unit sun direction (the log σ scales and the height
// rate do not enter the radiance) given that of radiance_forward's output.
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
