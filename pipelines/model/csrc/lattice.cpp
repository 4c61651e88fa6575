// The trilinear read of a channels-last lattice (the per-Gaussian read of the frustum lattice), and its
// backward in the values.

#include "medium.h"

using namespace sm;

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
