"""Checks the pure-torch stand-ins of torch_ext.py, forward and backward, through the authors'
own autograd wrappers (deep_point.VoxelMaxPoolFunction, deformattn MSDeformAttnFunction).

    /work/torchenv/bin/python tools/authors_reference/check_ext_grads.py --authors-src /work/authors_src

Checks (float64, tiny inputs):
  1. VoxelMaxPool forward and backward against a naive per-point loop written from the C++
     kernel (deep_point/src/point_deep.cpp), ties and dropped points included.
  2. VoxelMaxPool backward against finite differences (torch.autograd.gradcheck; distinct
     values, so the max is differentiable).
  3. VoxelMaxPool against torch's Tensor.scatter_reduce(amax, include_self=False), forward and
     gradient (no ties; with ties the two rules differ, shown in 4).
  4. Tie rule: two identical points in one cell both receive the whole cell gradient (the
     kernel's rule); scatter_reduce would give each half.
  5. MSDeformAttn forward against a naive bilinear loop written from the CUDA im2col kernel
     (h = y*H - 0.5, w = x*W - 0.5, zero outside), and its gradients against the loop's autograd.
  6. MSDeformAttn backward against finite differences (gradcheck), sampling points inside, on
     the border and outside the maps.
  7. MSDeformAttn against the authors' own `ms_deform_attn_core_pytorch` (F.grid_sample).
Exits 1 when any check fails.
"""
from __future__ import annotations

import argparse
import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import torch_ext  # noqa: E402

RESULTS = []


def report(name, ok, detail=""):
  RESULTS.append(ok)
  print(f"{'PASS' if ok else 'FAIL'}  {name}  {detail}")


def naive_voxel_maxpool(feat, ind, size, scale):
  """Per-point loop, the C++ kernel's order of operations. Returns (out, grad_fn)."""
  bs, c, n, _ = feat.shape
  out = torch.zeros((bs, c) + tuple(size), dtype=feat.dtype)
  cell = {}
  for b in range(bs):
    for i in range(n):
      idx = []
      ok = True
      for d in range(len(size)):
        # C++: int64_t(static_cast<float>(ind) * scale_rate[d]): float32 product, truncation
        t = int((torch.tensor(float(ind[b, i, d, 0]), dtype=torch.float32)
                 * torch.tensor(scale[d], dtype=torch.float32)).item())
        if not (0 <= t < size[d]):
          ok = False
        idx.append(t)
      cell[(b, i)] = tuple(idx) if ok else None
  # init: write (any) point's value, then max
  for b in range(bs):
    for i in range(n):
      if cell[(b, i)] is not None:
        for ch in range(c):
          out[(b, ch) + cell[(b, i)]] = feat[b, ch, i, 0]
  for b in range(bs):
    for i in range(n):
      if cell[(b, i)] is not None:
        for ch in range(c):
          k = (b, ch) + cell[(b, i)]
          if out[k] < feat[b, ch, i, 0]:
            out[k] = feat[b, ch, i, 0]

  def grad(gout):
    g = torch.zeros_like(feat)
    for b in range(bs):
      for i in range(n):
        if cell[(b, i)] is not None:
          for ch in range(c):
            k = (b, ch) + cell[(b, i)]
            if out[k] == feat[b, ch, i, 0]:
              g[b, ch, i, 0] = gout[k]
    return g
  return out, grad


def check_voxel(deep_point):
  torch.manual_seed(0)
  size, scale = (4, 5), (0.5, 0.5)
  bs, c, n = 2, 3, 40
  feat = torch.randn(bs, c, n, 1, dtype=torch.float64)
  # coords: mostly inside, some negative in (-1/scale, 0) (truncate to cell 0), some outside
  ind = torch.empty(bs, n, 2, 1, dtype=torch.float64)
  ind[:, :, 0, 0] = torch.rand(bs, n, dtype=torch.float64) * 9.0 - 1.5
  ind[:, :, 1, 0] = torch.rand(bs, n, dtype=torch.float64) * 11.0 - 1.5
  ind[0, 3] = ind[0, 2]            # a duplicated point: a tie in every channel
  feat[0, :, 3] = feat[0, :, 2]
  ind[1, 5, 0, 0] = -1.9           # truncates to 0 in int, but -1.9*0.5 = -0.95 -> cell 0
  ind[1, 6, 0, 0] = -2.5           # -1.25 -> -1: dropped

  f = feat.clone().requires_grad_(True)
  out = deep_point.VoxelMaxPoolFunction.apply(f, ind, size, scale)
  gout = torch.randn_like(out)
  out.backward(gout)
  ref, ref_grad = naive_voxel_maxpool(feat, ind, size, scale)
  report("voxel forward == naive C++ loop", torch.equal(out.detach(), ref),
         f"max|diff|={float((out.detach() - ref).abs().max()):.1e}")
  rg = ref_grad(gout)
  report("voxel backward == naive C++ loop (ties, dropped points)", torch.equal(f.grad, rg),
         f"max|diff|={float((f.grad - rg).abs().max()):.1e}")

  # gradcheck: distinct values (no ties), grads w.r.t. features
  feat2 = torch.randn(bs, c, n, 1, dtype=torch.float64, requires_grad=True)
  ind2 = ind.clone()
  ind2[0, 3] = ind2[0, 3] + 2.0
  ok = torch.autograd.gradcheck(lambda x: deep_point.VoxelMaxPoolFunction.apply(x, ind2, size, scale),
                                (feat2,), eps=1e-6, atol=1e-7, rtol=1e-5)
  report("voxel gradcheck (finite differences, float64)", bool(ok))

  # against scatter_reduce(amax)
  f3 = feat2.detach().clone().requires_grad_(True)
  out3 = deep_point.VoxelMaxPoolFunction.apply(f3, ind2, size, scale)
  g3 = torch.randn_like(out3)
  out3.backward(g3)
  flat, keep = torch_ext._cells(ind2, torch.tensor(size), torch.tensor(scale))
  ncell = size[0] * size[1]
  f4 = feat2.detach().clone().requires_grad_(True)
  idx = torch.where(keep, flat, torch.full_like(flat, ncell))[:, None, :].expand(bs, c, -1)
  sr = torch.zeros(bs, c, ncell + 1, dtype=torch.float64).scatter_reduce(
      2, idx, f4[..., 0], reduce="amax", include_self=False)[:, :, :ncell].reshape(out3.shape)
  sr.backward(g3)
  report("voxel forward == scatter_reduce(amax, include_self=False) on zeros",
         torch.equal(out3.detach(), sr.detach()))
  report("voxel grad == scatter_reduce(amax) grad (no ties)", torch.allclose(f3.grad, f4.grad, rtol=0, atol=0))

  # tie rule
  f5 = torch.tensor([[[[1.0], [1.0], [0.5]]]], dtype=torch.float64, requires_grad=True)
  i5 = torch.tensor([[[[0.2], [0.2]], [[0.3], [0.3]], [[0.1], [0.1]]]], dtype=torch.float64)
  o5 = deep_point.VoxelMaxPoolFunction.apply(f5, i5, (1, 1), (1.0, 1.0))
  o5.sum().backward()
  f6 = f5.detach().clone().requires_grad_(True)
  s6 = torch.zeros(1, 1, 1, dtype=torch.float64).scatter_reduce(
      2, torch.zeros(1, 1, 3, dtype=torch.int64), f6[..., 0], reduce="amax", include_self=False)
  s6.sum().backward()
  report("voxel tie rule: each tied point gets the whole gradient",
         f5.grad.flatten().tolist() == [1.0, 1.0, 0.0],
         f"kernel {f5.grad.flatten().tolist()} vs scatter_reduce {f6.grad.flatten().tolist()}")


def naive_msda(value, shapes, starts, loc, aw):
  """Per-sample bilinear loop, the CUDA kernel's arithmetic, differentiable through torch ops."""
  n, s, m, d = value.shape
  _, lq, _, nl, p, _ = loc.shape
  out = []
  for b in range(n):
    rows = []
    for q in range(lq):
      heads = []
      for h in range(m):
        acc = torch.zeros(d, dtype=value.dtype)
        for l in range(nl):
          hh_, ww_ = int(shapes[l, 0]), int(shapes[l, 1])
          st = int(starts[l])
          for pt in range(p):
            h_im = loc[b, q, h, l, pt, 1] * hh_ - 0.5
            w_im = loc[b, q, h, l, pt, 0] * ww_ - 0.5
            if not (h_im > -1 and w_im > -1 and h_im < hh_ and w_im < ww_):
              continue
            h_low, w_low = int(torch.floor(h_im)), int(torch.floor(w_im))
            lh, lw = h_im - h_low, w_im - w_low
            samp = torch.zeros(d, dtype=value.dtype)
            for (yy, xx, wgt) in ((h_low, w_low, (1 - lh) * (1 - lw)), (h_low, w_low + 1, (1 - lh) * lw),
                                  (h_low + 1, w_low, lh * (1 - lw)), (h_low + 1, w_low + 1, lh * lw)):
              if 0 <= yy < hh_ and 0 <= xx < ww_:
                samp = samp + wgt * value[b, st + yy * ww_ + xx, h]
            acc = acc + aw[b, q, h, l, pt] * samp
        heads.append(acc)
      rows.append(torch.cat(heads))
    out.append(torch.stack(rows))
  return torch.stack(out)


def check_msda(msda_func, core_pytorch):
  torch.manual_seed(1)
  shapes = torch.tensor([[3, 4], [2, 3]], dtype=torch.int64)
  starts = torch.tensor([0, 12], dtype=torch.int64)
  n, m, d, lq, nl, p = 1, 2, 3, 4, 2, 3
  s = 12 + 6
  value = torch.randn(n, s, m, d, dtype=torch.float64)
  # locations in [-0.3, 1.3]: inside, across the border and wholly outside
  loc = torch.rand(n, lq, m, nl, p, 2, dtype=torch.float64) * 1.6 - 0.3
  loc[0, 0, 0, 0, 0] = torch.tensor([1.4, 0.5])   # outside (x), zero output and gradient
  loc[0, 1, 1, 1, 2] = torch.tensor([0.02, 0.98])  # near a corner, partly outside
  aw = torch.softmax(torch.randn(n, lq, m, nl * p, dtype=torch.float64), -1).view(n, lq, m, nl, p)

  args = [t.clone().requires_grad_(True) for t in (value, loc, aw)]
  out = msda_func.apply(args[0], shapes, starts, args[1], args[2], 64)
  g = torch.randn_like(out)
  out.backward(g)
  nargs = [t.clone().requires_grad_(True) for t in (value, loc, aw)]
  ref = naive_msda(nargs[0], shapes, starts, nargs[1], nargs[2])
  ref.backward(g)
  report("msda forward == naive CUDA-kernel loop", torch.allclose(out.detach(), ref.detach(), rtol=1e-12, atol=1e-12),
         f"max|diff|={float((out.detach() - ref.detach()).abs().max()):.1e}")
  for name, a, b in zip(("value", "sampling_loc", "attn_weight"), args, nargs):
    report(f"msda grad {name} == naive loop autograd", torch.allclose(a.grad, b.grad, rtol=1e-10, atol=1e-12),
           f"max|diff|={float((a.grad - b.grad).abs().max()):.1e}")

  ok = torch.autograd.gradcheck(
      lambda v, l, w: msda_func.apply(v, shapes, starts, l, w, 64),
      tuple(t.clone().requires_grad_(True) for t in (value, loc, aw)), eps=1e-6, atol=1e-6, rtol=1e-4)
  report("msda gradcheck (finite differences, float64)", bool(ok))

  ref2 = core_pytorch(value, [(3, 4), (2, 3)], loc, aw)
  report("msda forward == authors' ms_deform_attn_core_pytorch (F.grid_sample)",
         torch.allclose(out.detach(), ref2, rtol=1e-12, atol=1e-12),
         f"max|diff|={float((out.detach() - ref2).abs().max()):.1e}")


def main():
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--authors-src", required=True, help="checkout of MinChoi0129/StreamMOS @ b5c890ab")
  a = ap.parse_args()
  torch.set_num_threads(1)
  torch_ext.install()
  sys.path.insert(0, os.path.abspath(a.authors_src))
  import deep_point  # the authors' wrapper, calling torch_ext
  from deformattn.functions import ms_deform_attn_func
  print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
  check_voxel(deep_point)
  check_msda(ms_deform_attn_func.MSDeformAttnFunction, ms_deform_attn_func.ms_deform_attn_core_pytorch)
  print(f"{sum(RESULTS)} passed, {len(RESULTS) - sum(RESULTS)} failed")
  sys.exit(0 if all(RESULTS) else 1)


if __name__ == "__main__":
  main()
