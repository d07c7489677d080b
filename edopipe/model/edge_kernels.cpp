// Fused CPU kernels for EDO-Net's message-passing edge block; edopipe/model/kernels.py builds
// them on first use and edopipe/model/edonet.py (_edge_sums_torch, _edge_sums_backward_torch)
// holds the same computation in torch operations, which the tests compare against.
//
// Layouts (float32, contiguous): proj (V*B, 4H) node rows [sender 1 | sender 2 | receiver 1 |
// receiver 2]; e and act (K, V, B*H), slot-major, the K1 order-1 slots first; sums and their
// gradient (V*B, 2H) [order 1 | order 2]; nbr (K*V,) int64, the sender node of each slot.
#include <torch/extension.h>
#include <algorithm>
#include <vector>

// act[k, v] = relu(sender_{order(k)}[nbr[k, v]] + receiver_{order(k)}[v] + e[k, v]);
// sums[v, order] = the sum of act over the slots of that order. One pass over e instead of
// one pass per elementwise operation; only act > 0 is kept (uint8), all the backward needs.
// HW > 0 fixes the hidden width at compile time (fully vectorised inner loops); 0: runtime H.
template <int64_t HW>
static void forward_loops(const float* P, const float* E, const int64_t* N, uint8_t* A, float* O,
                          int64_t K, int64_t V, int64_t B, int64_t H_, int64_t k1) {
  const int64_t H = HW > 0 ? HW : H_, BH = B * H;
  for (int64_t k = 0; k < K; ++k) {
    const int64_t o = k < k1 ? 0 : 1;
    for (int64_t v = 0; v < V; ++v) {
      const int64_t s = N[k * V + v];
      for (int64_t b = 0; b < B; ++b) {
        const float* __restrict__ src = P + (s * B + b) * 4 * H + o * H;
        const float* __restrict__ rcv = P + (v * B + b) * 4 * H + (2 + o) * H;
        const float* __restrict__ ev = E + (k * V + v) * BH + b * H;
        uint8_t* __restrict__ av = A + (k * V + v) * BH + b * H;
        float* __restrict__ out = O + (v * B + b) * 2 * H + o * H;
        float a[HW > 0 ? HW : 1024];  // two simple loops vectorise; one mixed loop does not
        for (int64_t i = 0; i < H; ++i) {
          a[i] = std::max(src[i] + rcv[i] + ev[i], 0.0f);
          out[i] += a[i];
        }
        for (int64_t i = 0; i < H; ++i) av[i] = a[i] > 0.0f;
      }
    }
  }
}

std::vector<torch::Tensor> edge_sums_forward(torch::Tensor proj, torch::Tensor e,
                                             torch::Tensor nbr, int64_t k1, int64_t B) {
  const int64_t K = e.size(0), V = e.size(1), H = e.size(2) / B;
  auto act = torch::empty(e.sizes(), e.options().dtype(torch::kUInt8));
  auto sums = torch::zeros({V * B, 2 * H}, e.options());
  const float* P = proj.data_ptr<float>();
  const float* E = e.data_ptr<float>();
  const int64_t* N = nbr.data_ptr<int64_t>();
  uint8_t* A = act.data_ptr<uint8_t>();
  float* O = sums.data_ptr<float>();
  TORCH_CHECK(H <= 1024, "edge kernels: hidden width above 1024");
  if (H == 32) {
    forward_loops<32>(P, E, N, A, O, K, V, B, H, k1);
  } else {
    forward_loops<0>(P, E, N, A, O, K, V, B, H, k1);
  }
  return {act, sums};
}

// g = grad_sums[v, order(k)] where act > 0 (the forward's mask); de = g, or de += g when accumulating over the
// message-passing steps; g is added to the sender projection of nbr[k, v] and to the
// receiver projection of v. Sequential, so every sum keeps one order (deterministic).
template <int64_t HW>
static void backward_loops(const float* G, const uint8_t* A, const int64_t* N, float* D, float* GP,
                           int64_t K, int64_t V, int64_t B, int64_t H_, int64_t k1,
                           bool accumulate) {
  const int64_t H = HW > 0 ? HW : H_, BH = B * H;
  for (int64_t k = 0; k < K; ++k) {
    const int64_t o = k < k1 ? 0 : 1;
    for (int64_t v = 0; v < V; ++v) {
      const int64_t s = N[k * V + v];
      for (int64_t b = 0; b < B; ++b) {
        const float* __restrict__ gv = G + (v * B + b) * 2 * H + o * H;
        const uint8_t* __restrict__ av = A + (k * V + v) * BH + b * H;
        float* __restrict__ dv = D + (k * V + v) * BH + b * H;
        float* __restrict__ send = GP + (s * B + b) * 4 * H + o * H;
        float* __restrict__ recv = GP + (v * B + b) * 4 * H + (2 + o) * H;
        if (accumulate) {
          for (int64_t i = 0; i < H; ++i) {
            const float g = av[i] ? gv[i] : 0.0f;  // a blend, not a branch
            dv[i] += g;
            send[i] += g;
            recv[i] += g;
          }
        } else {
          for (int64_t i = 0; i < H; ++i) {
            const float g = av[i] ? gv[i] : 0.0f;
            dv[i] = g;
            send[i] += g;
            recv[i] += g;
          }
        }
      }
    }
  }
}

torch::Tensor edge_sums_backward(torch::Tensor grad, torch::Tensor act, torch::Tensor nbr,
                                 int64_t k1, int64_t B, torch::Tensor de, bool accumulate) {
  const int64_t K = act.size(0), V = act.size(1), H = act.size(2) / B;
  auto grad_proj = torch::zeros({V * B, 4 * H}, grad.options());
  const float* G = grad.data_ptr<float>();
  const uint8_t* A = act.data_ptr<uint8_t>();
  const int64_t* N = nbr.data_ptr<int64_t>();
  float* D = de.data_ptr<float>();
  float* GP = grad_proj.data_ptr<float>();
  if (H == 32) {
    backward_loops<32>(G, A, N, D, GP, K, V, B, H, k1, accumulate);
  } else {
    backward_loops<0>(G, A, N, D, GP, K, V, B, H, k1, accumulate);
  }
  return grad_proj;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("edge_sums_forward", &edge_sums_forward, "EDO-Net edge block, forward");
  m.def("edge_sums_backward", &edge_sums_backward, "EDO-Net edge block, backward");
}
