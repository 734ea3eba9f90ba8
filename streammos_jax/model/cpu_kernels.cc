// CPU kernels as XLA FFI handlers: the weight gradient of NHWC convolutions.
//
// XLA:CPU computes a convolution's weight gradient at a quarter to a third of the forward's
// GFLOP/s; this kernel does it as register-blocked outer products (one pass over the output
// pixels per tap), at 65-130 % of the forward's rate (docs/SPEED.md). conv_grad.py uses it in
// the custom VJP of the model's convolutions on CPU.
//
// Built on first use by cpu_kernels.py (g++ -O3 -march=native, no fast-math; FMA contraction on).

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <memory>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Runs body(chunk) for chunk in [0, chunks) on the calling thread and, when the pool has a
// second thread, on one pool task too. Chunks are taken from a shared counter, so the caller
// never waits for a task that has not started: if the pool is busy it does every chunk itself.
template <typename F>
void ParallelChunks(ffi::ThreadPool& pool, int64_t chunks, F body) {
  const int64_t helpers = std::min<int64_t>(chunks, pool.num_threads()) - 1;
  if (helpers < 1) {
    for (int64_t c = 0; c < chunks; ++c) body(c);
    return;
  }
  struct Shared {
    std::atomic<int64_t> next{0};
    std::atomic<int64_t> done{0};
    std::mutex mu;
    std::condition_variable cv;
  };
  auto shared = std::make_shared<Shared>();
  auto run = [shared, chunks, body]() {
    for (int64_t c; (c = shared->next.fetch_add(1)) < chunks;) {
      body(c);
      if (shared->done.fetch_add(1) + 1 == chunks) {
        std::lock_guard<std::mutex> lock(shared->mu);
        shared->cv.notify_all();
      }
    }
  };
  for (int64_t t = 0; t < helpers; ++t) pool.Schedule([run]() { run(); });
  run();
  std::unique_lock<std::mutex> lock(shared->mu);
  shared->cv.wait(lock, [&] { return shared->done.load() == chunks; });
}

// ---------------------------------------------------------------- convolution weight gradient

typedef float v16 __attribute__((vector_size(64), aligned(4)));   // 16 floats, unaligned access

inline v16 Splat(float v) { return v16{v, v, v, v, v, v, v, v, v, v, v, v, v, v, v, v}; }

// acc[ci * D + 16 di + l] += sum_j x[j xs + ci] g[j D + 16 di + l], ci < CB, di < DB: a block of
// CB input x 16 DB output channels of one tap, over J output pixels, in registers.
template <int CB, int DB>
inline void Micro(const float* x, int64_t xs, const float* g, int64_t d, int64_t j_n, float* acc) {
  v16 a[CB][DB];   // this pass's sums start at zero and are added to acc at the end: two-level
  for (int ci = 0; ci < CB; ++ci)   // summation, rounding error ~ (J + pixels / J) eps, not pixels eps
    for (int di = 0; di < DB; ++di) a[ci][di] = Splat(0.0f);
  for (int64_t j = 0; j < j_n; ++j) {
    const float* xj = x + j * xs;
    const float* gj = g + j * d;
    v16 gv[DB];
    for (int di = 0; di < DB; ++di) gv[di] = *reinterpret_cast<const v16*>(gj + 16 * di);
    for (int ci = 0; ci < CB; ++ci) {
      const v16 b = Splat(xj[ci]);
      for (int di = 0; di < DB; ++di) a[ci][di] += b * gv[di];
    }
  }
  for (int ci = 0; ci < CB; ++ci)
    for (int di = 0; di < DB; ++di) {
      v16* dst = reinterpret_cast<v16*>(acc + ci * d + 16 * di);
      *dst = *dst + a[ci][di];
    }
}

// acc[C, D] += X^T G over j_n pixels: X rows x + j xs (C channels), G rows g + j D.
template <int CB, int DB>
void TapBlock(const float* x, int64_t xs, const float* g, int64_t c, int64_t d, int64_t j_n,
              float* acc) {
  const int64_t dv = d - d % (16 * DB);
  int64_t c0 = 0;
  for (; c0 + CB <= c; c0 += CB)
    for (int64_t d0 = 0; d0 < dv; d0 += 16 * DB)
      Micro<CB, DB>(x + c0, xs, g + d0, d, j_n, acc + c0 * d + d0);
  for (; c0 < c; ++c0)
    for (int64_t d0 = 0; d0 < dv; d0 += 16 * DB)
      Micro<1, DB>(x + c0, xs, g + d0, d, j_n, acc + c0 * d + d0);
  for (int64_t ci = 0; ci < c && dv < d; ++ci) {   // output channels left over: plain loops
    for (int64_t di = dv; di < d; ++di) {
      float sum = 0.0f;
      for (int64_t j = 0; j < j_n; ++j) sum += x[j * xs + ci] * g[j * d + di];
      acc[ci * d + di] += sum;
    }
  }
}

// dW[a, b, :, :] = sum over output pixels (n, i, j) of x[n, i s + a - ph, j s + b - pw, :]^T
// g[n, i, j, :] (zero padding): the weight gradient of an NHWC / HWIO convolution with stride s
// and padding (ph, pw). Output rows are split over the threads, each with its own sums; the
// partial sums are added in chunk order, so the result does not depend on the scheduling.
ffi::Error ConvWeightGradImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x_buf,
                              ffi::Buffer<ffi::F32> g_buf, ffi::ResultBuffer<ffi::F32> out,
                              int64_t stride, int64_t ph, int64_t pw) {
  const auto xd = x_buf.dimensions();
  const auto gd = g_buf.dimensions();
  const auto od = out->dimensions();
  if (xd.size() != 4 || gd.size() != 4 || od.size() != 4 || xd[0] != gd[0] || od[2] != xd[3] ||
      od[3] != gd[3] || stride < 1) {
    return ffi::Error::InvalidArgument(
        "conv_weight_grad: x [N, H, W, C], g [N, Ho, Wo, D], out [kh, kw, C, D] expected");
  }
  const int64_t n = xd[0], h = xd[1], w = xd[2], c = xd[3];
  const int64_t ho = gd[1], wo = gd[2], d = gd[3], kh = od[0], kw = od[1];
  const float* x = x_buf.typed_data();
  const float* g = g_buf.typed_data();
  float* o = out->typed_data();
  const int64_t size = kh * kw * c * d, rows = n * ho;
  const int64_t chunks = std::max<int64_t>(1, std::min<int64_t>({pool.num_threads(), 8, rows}));
  std::vector<std::vector<float>> partial(chunks - 1, std::vector<float>(size, 0.0f));
  std::fill(o, o + size, 0.0f);
  constexpr int64_t kSegment = 256;   // output pixels per register pass (G rows stay in L1 / L2)
  ParallelChunks(pool, chunks, [&](int64_t chunk) {
    float* acc = chunk == 0 ? o : partial[chunk - 1].data();
    const int64_t r0 = rows * chunk / chunks, r1 = rows * (chunk + 1) / chunks;
    for (int64_t row = r0; row < r1; ++row) {
      const int64_t b_n = row / ho, i = row % ho;
      for (int64_t a = 0; a < kh; ++a) {
        const int64_t r = i * stride + a - ph;
        if (r < 0 || r >= h) continue;
        for (int64_t b = 0; b < kw; ++b) {
          // output columns j whose input column q = j s + b - pw lies in [0, w)
          int64_t j_lo = 0;
          while (j_lo < wo && j_lo * stride + b - pw < 0) ++j_lo;
          int64_t j_hi = wo;
          while (j_hi > j_lo && (j_hi - 1) * stride + b - pw >= w) --j_hi;
          float* acc_t = acc + (a * kw + b) * c * d;
          for (int64_t j0 = j_lo; j0 < j_hi; j0 += kSegment) {
            const int64_t j_n = std::min(kSegment, j_hi - j0);
            const float* xs = x + ((b_n * h + r) * w + (j0 * stride + b - pw)) * c;
            const float* gs = g + ((b_n * ho + i) * wo + j0) * d;
            if (d % 32 == 0) {
              TapBlock<6, 2>(xs, stride * c, gs, c, d, j_n, acc_t);
            } else {
              TapBlock<12, 1>(xs, stride * c, gs, c, d, j_n, acc_t);
            }
          }
        }
      }
    }
  });
  for (const auto& p : partial)
    for (int64_t k = 0; k < size; ++k) o[k] += p[k];
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(StreamMOSConvWeightGrad, ConvWeightGradImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("stride")
                                  .Attr<int64_t>("ph")
                                  .Attr<int64_t>("pw"));
