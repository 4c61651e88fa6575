// The ray integrals: integrate_forward (one fused pass per ray) and integrate_backward (see medium.h).

#include "medium.h"

using namespace sm;

std::vector<at::Tensor> integrate_forward(const std::vector<at::Tensor>& field, double sigma_unit, bool water,
                                          at::Tensor origins, at::Tensor dirs, at::Tensor t_nodes,
                                          int64_t num_threads) {
  const Field f = make_field(field, sigma_unit, water);
  const at::Tensor& grid = field[0];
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
  const bool two = f.two_transmittances();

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
        rd[3 * (k + 1) + a] = two ? std::exp(-od[a]) : rb[3 * (k + 1) + a];
        rs[3 * (k + 1) + a] = sc[a];
      }
    }
  }
  return {trans_d, trans_b, scatter};
}

// Gradients of the raw grid, the log σ scales, the height rate, the ambient and sun radiance, the unit sun
// direction and the options' κ [3], (w, g) [2] and ℓ [1] (zeros where off), given the gradients of τ_D, τ_B
// and S at every node.
std::vector<at::Tensor> integrate_backward(const std::vector<at::Tensor>& field, double sigma_unit, bool water,
                                           at::Tensor origins, at::Tensor dirs, at::Tensor t_nodes,
                                           at::Tensor g_trans_d, at::Tensor g_trans_b, at::Tensor g_scatter,
                                           int64_t num_threads) {
  const Field f = make_field(field, sigma_unit, water);
  const at::Tensor& grid = field[0];
  for (const auto* t : {&origins, &dirs, &t_nodes, &g_trans_d, &g_trans_b, &g_scatter}) check_f32(*t, "ray tensor");
  const int64_t rays = t_nodes.size(0), nodes = t_nodes.size(1), ch = f.channels;
  const int n_sigma = water ? 6 : 3;
  const int off = n_sigma;
  const bool two = f.two_transmittances();
  const float* po = origins.data_ptr<float>();
  const float* pd = dirs.data_ptr<float>();
  const float* pt = t_nodes.data_ptr<float>();
  const float* gd_all = g_trans_d.data_ptr<float>();
  const float* gb_all = g_trans_b.data_ptr<float>();
  const float* gs_all = g_scatter.data_ptr<float>();
  const bool parallel = rays * nodes >= 2048;
  const int threads = parallel ? static_cast<int>(std::max<int64_t>(num_threads, 1)) : 1;
  // per thread: the grid's gradient, then the globals (GlobalSlot)
  constexpr int kGlobals = kNumGlobals;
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
          row_td[3 * (k + 1) + a] = two ? std::exp(-od[a]) : row_tb[3 * (k + 1) + a];
        }
      }
      // reverse scan: g_inc_k = Σ_{j>k} gS_j; g_σ_j += Δ_j Σ_{k>j} g_O_k with g_O_k = −T_k g_T_k (total)
      // row_sb / row_sd are overwritten by the gradients of σ_B / σ_D, row_l by that of L
      float suffix_s[3] = {0, 0, 0}, suffix_ob[3] = {0, 0, 0}, suffix_od[3] = {0, 0, 0};
      for (int64_t k = kk; k >= 0; --k) {
        for (int a = 0; a < 3; ++a) {
          // node k: its transmittance's total gradient (direct, plus the increment it weights)
          float g_tb = gb[3 * k + a] + (two ? 0.0f : gd[3 * k + a]);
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
            float g_sigma_d = two ? delta * suffix_od[a] : 0.0f;
            row_sb[3 * k + a] = g_sigma_b;
            row_sd[3 * k + a] = g_sigma_d;
          }
          suffix_ob[a] += -row_tb[3 * k + a] * g_tb;
          if (two) suffix_od[a] += -row_td[3 * k + a] * gd[3 * k + a];
        }
      }
      // per interval: decode and phase backward, scattered into the grid with the trilinear weights
      for (int64_t k = 0; k < kk; ++k) {
        const Sample& s = samples[k];
        float g_raw[kMaxChannels] = {0};
        float g_height = 0.0f;
        float g_l[3], g_sd[3], g_sb[3];
        for (int a = 0; a < 3; ++a) {
          g_l[a] = row_l[3 * k + a];
          // one extinction (fog without κ): σ_B and σ_D are the same numbers, their gradients summed in row_sb
          g_sd[a] = two ? row_sd[3 * k + a] : row_sb[3 * k + a];
          g_sb[a] = two ? row_sb[3 * k + a] : 0.0f;
        }
        // L = ρ (L_amb + E τ_l f_p); τ_l's share of σ_D's gradient lands in g_sd
        inscatter_backward(f, s, s.sc, omega_out, g_l, off, g_raw, g_glob.data(), g_sd);
        if (f.veil) {  // σ_B = κ σ_D
          for (int a = 0; a < 3; ++a) {
            g_glob[kGVeil + a] += g_sb[a] * s.sigma_d[a];
            g_sd[a] += g_sb[a] * f.veil_ratio[a];
          }
        }
        sigma_backward(f, s, g_sd, g_sb, g_raw, g_glob.data(), g_height);
        if (!s.clamped) g_glob[kGHeight] += g_height * (-s.height);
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
  return global_gradients(grid.options(), g_grid, glob, n_sigma);
}
