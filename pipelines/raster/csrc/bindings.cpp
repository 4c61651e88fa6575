// The native rasterizer's Python module (torch.utils.cpp_extension builds it; see native.py).

// pybind and torch's tensor casters only: torch/extension.h (the whole C++ frontend) took 25 s of a cold build
// for this file alone, this header 8 s
#include <torch/csrc/utils/pybind.h>

#include "rasterize.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("project", &project, "3DGS projection (CPU)");
  m.def("rasterize_forward", &rasterize_forward, "tile binning and front-to-back compositing (CPU)");
  m.def("rasterize_backward", &rasterize_backward, "reverse compositing backward (CPU)");
  m.def("project_backward", &project_backward, "projection backward (CPU)");
}
