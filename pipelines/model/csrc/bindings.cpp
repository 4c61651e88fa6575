// The native medium kernels' Python module (torch.utils.cpp_extension builds it; see medium_native.py).

// pybind and torch's tensor casters only: torch/extension.h (the whole C++ frontend) took 25 s of a cold build
// for this file alone, this header 8 s
#include <torch/csrc/utils/pybind.h>

#include "medium.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("integrate_forward", &integrate_forward, "medium ray integrals, fused lookup + in-scatter (CPU)");
  m.def("integrate_backward", &integrate_backward, "their backward (CPU)");
  m.def("radiance_forward", &radiance_forward, "in-scattered radiance at points toward several directions (CPU)");
  m.def("radiance_backward", &radiance_backward, "its backward (CPU)");
  m.def("trilinear_forward", &trilinear_forward, "trilinear read of a channels-last grid (CPU)");
  m.def("trilinear_backward", &trilinear_backward, "its backward in the grid values (CPU)");
  m.def("total_variation", &total_variation, "squared-difference total variation and its gradient (CPU)");
}
