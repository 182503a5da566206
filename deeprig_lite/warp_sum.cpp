// Eq. 3.2's warp-and-sum in one pass (deeprig_lite/warp_kernel.py builds and calls it; the CPU kernel behind the renderer's
// "fused" layout): out[b, y, x, :] = sum_j bilinear(layers[b, j], grid[b, j, y, x]), zeros outside, align_corners=False,
// the same samples as torch's grid_sample followed by the sum over the m joints, without the m moved layers in memory.
// layers (N, m, Hi, Wi, 4) channels last, grid (N, m, Ho, Wo, 2) normalised (x, y) -> out (N, Ho, Wo, 4). The backward
// scatters into one copy of the layers' gradient per thread (no atomics) and sums them.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <cmath>
#include <vector>


torch::Tensor warp_sum_forward(torch::Tensor layers, torch::Tensor grid) {
  // layers (N, m, Hi, Wi, 4) channels last
  const int64_t N = layers.size(0), m = layers.size(1), Hi = layers.size(2), Wi = layers.size(3);
  const int64_t Ho = grid.size(2), Wo = grid.size(3);
  auto out = torch::empty({N, Ho, Wo, 4}, layers.options());
  const float* L = layers.data_ptr<float>();
  const float* G = grid.data_ptr<float>();
  float* O = out.data_ptr<float>();
  at::parallel_for(0, N * Ho, 16, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / Ho, ho = r % Ho;
      float* orow = O + r * Wo * 4;
      for (int64_t k = 0; k < Wo * 4; ++k) orow[k] = 0.f;
      for (int64_t j = 0; j < m; ++j) {
        const float* g = G + (((b * m + j) * Ho + ho) * Wo) * 2;
        const float* l = L + (b * m + j) * Hi * Wi * 4;
        for (int64_t wo = 0; wo < Wo; ++wo) {
          const float ix = ((g[2 * wo] + 1.f) * Wi - 1.f) * 0.5f, iy = ((g[2 * wo + 1] + 1.f) * Hi - 1.f) * 0.5f;
          const float fx = std::floor(ix), fy = std::floor(iy);
          const int64_t x0 = (int64_t)fx, y0 = (int64_t)fy, x1 = x0 + 1, y1 = y0 + 1;
          const float wx1 = ix - fx, wx0 = 1.f - wx1, wy1 = iy - fy, wy0 = 1.f - wy1;
          const bool vx0 = x0 >= 0 && x0 < Wi, vx1 = x1 >= 0 && x1 < Wi, vy0 = y0 >= 0 && y0 < Hi, vy1 = y1 >= 0 && y1 < Hi;
          float* o = orow + wo * 4;
          if (x0 >= 0 && x1 < Wi && y0 >= 0 && y1 < Hi) {  // inside: all four corners, no tests
            const float* p0 = l + (y0 * Wi + x0) * 4;
            const float* p1 = p0 + Wi * 4;
            const float w00 = wy0 * wx0, w01 = wy0 * wx1, w10 = wy1 * wx0, w11 = wy1 * wx1;
            for (int c = 0; c < 4; ++c) o[c] += w00 * p0[c] + w01 * p0[4 + c] + w10 * p1[c] + w11 * p1[4 + c];
            continue;
          }
          if (!((vx0 || vx1) && (vy0 || vy1))) continue;
          if (vy0 && vx0) { const float w = wy0 * wx0; const float* p = l + (y0 * Wi + x0) * 4; for (int c = 0; c < 4; ++c) o[c] += w * p[c]; }
          if (vy0 && vx1) { const float w = wy0 * wx1; const float* p = l + (y0 * Wi + x1) * 4; for (int c = 0; c < 4; ++c) o[c] += w * p[c]; }
          if (vy1 && vx0) { const float w = wy1 * wx0; const float* p = l + (y1 * Wi + x0) * 4; for (int c = 0; c < 4; ++c) o[c] += w * p[c]; }
          if (vy1 && vx1) { const float w = wy1 * wx1; const float* p = l + (y1 * Wi + x1) * 4; for (int c = 0; c < 4; ++c) o[c] += w * p[c]; }
        }
      }
    }
  });
  return out;  // (N, Ho, Wo, 4)
}

std::vector<torch::Tensor> warp_sum_backward(torch::Tensor gout, torch::Tensor layers, torch::Tensor grid) {
  // gout (N, Ho, Wo, 4), layers (N, m, Hi, Wi, 4) channels last
  const int64_t N = layers.size(0), m = layers.size(1), Hi = layers.size(2), Wi = layers.size(3);
  const int64_t Ho = grid.size(2), Wo = grid.size(3);
  const int64_t threads = at::get_num_threads();
  // with a batch of at least one sample per thread, each thread takes whole samples and writes their gradient alone;
  // else (one character's layers for all poses) each thread scatters into a copy of its own, summed at the end
  const bool by_sample = N >= threads;
  auto glayers_t = torch::zeros({by_sample ? 1 : threads, N, m, Hi, Wi, 4}, layers.options());
  auto ggrid = torch::empty_like(grid);
  const float* L = layers.data_ptr<float>();
  const float* G = grid.data_ptr<float>();
  const float* GO = gout.data_ptr<float>();
  float* GLt = glayers_t.data_ptr<float>();
  float* GG = ggrid.data_ptr<float>();
  const int64_t lsize = N * m * Hi * Wi * 4;
  auto rows = [&](int64_t begin, int64_t end, float* GL) {
    for (int64_t r = begin; r < end; ++r) {
      const int64_t b = r / Ho, ho = r % Ho;
      const float* gorow = GO + r * Wo * 4;
      for (int64_t j = 0; j < m; ++j) {
        const int64_t gbase = (((b * m + j) * Ho + ho) * Wo) * 2;
        const float* g = G + gbase;
        float* gg = GG + gbase;
        const float* l = L + (b * m + j) * Hi * Wi * 4;
        float* gl = GL + (b * m + j) * Hi * Wi * 4;
        for (int64_t wo = 0; wo < Wo; ++wo) {
          const float ix = ((g[2 * wo] + 1.f) * Wi - 1.f) * 0.5f, iy = ((g[2 * wo + 1] + 1.f) * Hi - 1.f) * 0.5f;
          const float fx = std::floor(ix), fy = std::floor(iy);
          const int64_t x0 = (int64_t)fx, y0 = (int64_t)fy, x1 = x0 + 1, y1 = y0 + 1;
          const float wx1 = ix - fx, wx0 = 1.f - wx1, wy1 = iy - fy, wy0 = 1.f - wy1;
          const bool vx0 = x0 >= 0 && x0 < Wi, vx1 = x1 >= 0 && x1 < Wi, vy0 = y0 >= 0 && y0 < Hi, vy1 = y1 >= 0 && y1 < Hi;
          const float* go = gorow + wo * 4;
          float d00 = 0.f, d01 = 0.f, d10 = 0.f, d11 = 0.f;  // go . corner value
          if (x0 >= 0 && x1 < Wi && y0 >= 0 && y1 < Hi) {  // inside: all four corners, no tests
            const int64_t q0 = (y0 * Wi + x0) * 4, q1 = q0 + Wi * 4;
            const float w00 = wy0 * wx0, w01 = wy0 * wx1, w10 = wy1 * wx0, w11 = wy1 * wx1;
            for (int c = 0; c < 4; ++c) {
              d00 += go[c] * l[q0 + c]; d01 += go[c] * l[q0 + 4 + c]; d10 += go[c] * l[q1 + c]; d11 += go[c] * l[q1 + 4 + c];
              gl[q0 + c] += w00 * go[c]; gl[q0 + 4 + c] += w01 * go[c]; gl[q1 + c] += w10 * go[c]; gl[q1 + 4 + c] += w11 * go[c];
            }
          } else if ((vx0 || vx1) && (vy0 || vy1)) {
          if (vy0 && vx0) { const int64_t q = (y0 * Wi + x0) * 4; const float w = wy0 * wx0; for (int c = 0; c < 4; ++c) { d00 += go[c] * l[q + c]; gl[q + c] += w * go[c]; } }
          if (vy0 && vx1) { const int64_t q = (y0 * Wi + x1) * 4; const float w = wy0 * wx1; for (int c = 0; c < 4; ++c) { d01 += go[c] * l[q + c]; gl[q + c] += w * go[c]; } }
          if (vy1 && vx0) { const int64_t q = (y1 * Wi + x0) * 4; const float w = wy1 * wx0; for (int c = 0; c < 4; ++c) { d10 += go[c] * l[q + c]; gl[q + c] += w * go[c]; } }
          if (vy1 && vx1) { const int64_t q = (y1 * Wi + x1) * 4; const float w = wy1 * wx1; for (int c = 0; c < 4; ++c) { d11 += go[c] * l[q + c]; gl[q + c] += w * go[c]; } }
          }
          gg[2 * wo] = (wy0 * (d01 - d00) + wy1 * (d11 - d10)) * Wi * 0.5f;
          gg[2 * wo + 1] = (wx0 * (d10 - d00) + wx1 * (d11 - d01)) * Hi * 0.5f;
        }
      }
    }
  };
  if (by_sample) {
    at::parallel_for(0, N, 1, [&](int64_t b0, int64_t b1) { rows(b0 * Ho, b1 * Ho, GLt); });
  } else {
    at::parallel_for(0, N * Ho, 16, [&](int64_t begin, int64_t end) { rows(begin, end, GLt + at::get_thread_num() * lsize); });
  }
  return {by_sample || threads == 1 ? glayers_t[0] : glayers_t.sum(0), ggrid};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, mod) {
  mod.def("forward", &warp_sum_forward, "Eq. 3.2 warp and sum: (N, m, Hi, Wi, 4), (N, m, Ho, Wo, 2) -> (N, Ho, Wo, 4)");
  mod.def("backward", &warp_sum_backward, "its gradients with respect to the layers and the grid");
}
