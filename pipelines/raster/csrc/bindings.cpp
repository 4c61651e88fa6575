// The native rasterizer's Python module (torch.utils.cpp_extension builds it; see native.py).

#include <torch/extension.h>

#include "rasterize.h"

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("project", &project, "3DGS projection (CPU)");
  m.def("rasterize_forward", &rasterize_forward, "tile binning and front-to-back compositing (CPU)");
  m.def("rasterize_backward", &rasterize_backward, "reverse compositing backward (CPU)");
  m.def("project_backward", &project_backward, "projection backward (CPU)");
}
