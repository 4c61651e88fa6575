// The grid's squared-difference total variation and its gradient, in one pass.

#include "medium.h"

using namespace sm;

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
