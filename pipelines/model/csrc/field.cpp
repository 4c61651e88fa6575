// The field's tensors, bound once (kFieldTensors), read into the Field every stage samples.

#include "medium.h"

namespace sm {

Field make_field(const std::vector<at::Tensor>& tensors, double sigma_unit, bool water) {
  TORCH_CHECK(tensors.size() == kNumFieldTensors, "the medium field takes ", kNumFieldTensors, " tensors, got ",
              tensors.size());
  for (int i = 0; i < kNumFieldTensors; ++i) check_f32(tensors[i], kFieldTensors[i]);
  const at::Tensor &grid = tensors[0], &scale = tensors[1], &height_rate = tensors[2], &ambient = tensors[3],
                   &sun = tensors[4], &sun_dir = tensors[5], &center = tensors[6], &half = tensors[7],
                   &up = tensors[8], &veil_ratio = tensors[9], &phase = tensors[10], &light_path = tensors[11];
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
  // the options: an empty tensor is an option that is off
  f.veil = veil_ratio.numel() > 0;
  TORCH_CHECK(!f.veil || (veil_ratio.numel() == 3 && !water), "veil_ratio must be empty or 3 values (fog only)");
  for (int a = 0; a < 3; ++a) f.veil_ratio[a] = f.veil ? veil_ratio.data_ptr<float>()[a] : 1.0f;
  f.mixture = phase.numel() > 0;
  TORCH_CHECK(!f.mixture || phase.numel() == 2, "phase must be empty or (w, g)");
  f.mix_w = f.mixture ? phase.data_ptr<float>()[0] : 0.0f;
  f.mix_g = f.mixture ? phase.data_ptr<float>()[1] : 0.0f;
  f.light = light_path.numel() > 0;
  TORCH_CHECK(!f.light || light_path.numel() == 1, "light_path must be empty or one value");
  f.light_path = f.light ? light_path.data_ptr<float>()[0] : 0.0f;
  return f;
}

}  // namespace sm
