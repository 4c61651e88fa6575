// Projection and its backward: mean2d, conic, depth, radius, tile rect and row extent per Gaussian;
// conic -> cov2d -> (J, cov_cam) -> cov3d -> quats / scales, mean2d / z -> means.

#include "rasterize.h"

using namespace sr;

// ---------------------------------------------------------------------------------------------------
// Projection

std::vector<at::Tensor> project(at::Tensor means, at::Tensor quats, at::Tensor scales,
                                   at::Tensor opacities, at::Tensor viewmat, double fx, double fy,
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
  auto means2d = at::zeros({n, 2}, f32);
  auto conics = at::zeros({n, 3}, f32);
  auto depths = at::empty({n}, f32);
  auto radii = at::zeros({n}, f32.dtype(at::kInt));
  auto rects = at::zeros({n, 4}, f32.dtype(at::kInt));
  // (x, y) half-extents of the alpha >= 1/255 region and that ellipse's bound kq (row_chord); -1: none
  auto row_extent = at::full({n, 3}, -1.0f, f32);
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
// Backward projection

std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor quats, at::Tensor scales,
                                            at::Tensor viewmat, double fx, double fy, double cx, double cy,
                                            int64_t width, int64_t height, double near_plane, double far_plane,
                                            at::Tensor radii, at::Tensor d_means2d, at::Tensor d_conics,
                                            at::Tensor d_depths, int64_t num_threads) {
  const int64_t n = means.size(0);
  const Cam cam = make_cam(viewmat, fx, fy, cx, cy, width, height, near_plane, far_plane);
  auto f32 = means.options();
  auto d_means = at::zeros({n, 3}, f32);
  auto d_quats = at::zeros({n, 4}, f32);
  auto d_scales = at::zeros({n, 3}, f32);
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
