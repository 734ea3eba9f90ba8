"""Pure-torch stand-ins for the two compiled extensions of the authors' StreamMOS release.

The authors' Python wrappers stay unchanged and call into these modules:

- `point_deep.cpu_kernel` / `point_deep.cuda_kernel` (their `deep_point/src/*`), called by
  `deep_point.VoxelMaxPoolFunction`: point-to-grid max scatter (`VoxelMaxPool`).
- `MultiScaleDeformableAttention` (their `deformattn/src/*`), called by
  `deformattn.functions.MSDeformAttnFunction`: multi-scale deformable attention.

`install()` puts them into `sys.modules` before the authors' modules are imported. Nothing of the
authors' code is copied here; the kernels are re-implemented from the semantics documented in
../shared/reference/authors-parity/README.md and the C++/CUDA sources:

VoxelMaxPool (deep_point/src/point_deep.cpp, point_deep_cuda_kernel.cu)
  forward(pcds_feat (BS,C,N,1), pcds_ind (BS,N,D,1), voxel_out zeros (BS,C,*size), ...):
    cell_d = int64(float32(pcds_ind[..., d]) * float32(scale_rate[d]))   (truncation toward 0)
    a point with any cell_d outside [0, size_d) is dropped; voxel_out[cell] = max over the points
    of the cell (the kernel first writes one point's value, then takes maxima, so the zero init
    does not take part); empty cells stay 0. voxel_max_idx gets the flat offset of the cell of
    channel 0 (-1 for dropped points), as the CUDA kernel writes it (the CPU kernel leaves it -1;
    nobody reads it on CPU).
  backward: grad_pcds_feat[b,c,n] = grad_voxel_out[b,c,cell(n)] for EVERY point whose value equals
    the cell's max (ties: each tied point gets the whole cell gradient, it is not split; a
    dropped point gets 0). This is the kernel's rule (`voxel_out == pcds_feat` test), not torch's
    scatter_reduce(amax) rule (which splits the gradient evenly among ties).

MSDeformAttn (deformattn/src/cuda/ms_deform_im2col_cuda.cuh)
  forward(value (N,S,M,D), spatial_shapes (L,2) [H,W], level_start_index (L,),
          sampling_loc (N,Lq,M,L,P,2) (x,y) in [0,1], attn_weight (N,Lq,M,L,P), im2col_step)
    -> (N, Lq, M*D): sum over l,p of attn * bilinear(value_l, h = y*H - 0.5, w = x*W - 0.5),
    corners outside the map read 0 (same as grid_sample(2*loc-1, bilinear, zeros,
    align_corners=False)).
  backward(..., grad_output, im2col_step) -> [grad_value, grad_sampling_loc, grad_attn_weight],
    computed here by autograd through the same pure-torch forward (grid_sample's backward).
"""
from __future__ import annotations

import sys
import types

import torch
import torch.nn.functional as F


# ----------------------------------------------------------------------------- VoxelMaxPool

def _cells(pcds_ind, output_size, scale_rate):
  """Flat cell index (BS, N) into prod(output_size), and a keep mask (BS, N)."""
  bs, n, d = pcds_ind.shape[0], pcds_ind.shape[1], pcds_ind.shape[2]
  sizes = [int(s) for s in output_size.tolist()]
  scale = scale_rate.to(torch.float32)
  flat = torch.zeros((bs, n), dtype=torch.int64)
  keep = torch.ones((bs, n), dtype=torch.bool)
  for k in range(d):
    # C++: int64_t(static_cast<float>(ind) * scale_rate[d]) -> float32 product, truncation
    idx = (pcds_ind[:, :, k, 0].to(torch.float32) * scale[k]).to(torch.int64)
    keep &= (idx >= 0) & (idx < sizes[k])
    flat = flat * sizes[k] + idx.clamp(0, sizes[k] - 1)
  return flat, keep


def voxel_maxpooling_cpu_forward(pcds_feat, pcds_ind, voxel_out, voxel_max_idx,
                                 voxel_out_size, voxel_out_stride, output_size, scale_rate):
  bs, c = pcds_feat.shape[0], pcds_feat.shape[1]
  flat, keep = _cells(pcds_ind, output_size, scale_rate)
  ncell = int(torch.prod(output_size).item())
  src = pcds_feat[:, :, :, 0]                                    # (BS, C, N)
  idx = torch.where(keep, flat, torch.full_like(flat, ncell))    # dropped -> spare cell
  idx = idx[:, None, :].expand(bs, c, -1)
  out = torch.zeros((bs, c, ncell + 1), dtype=pcds_feat.dtype)
  out = out.scatter_reduce(2, idx, src, reduce="amax", include_self=False)
  with torch.no_grad():
    voxel_out.copy_(out[:, :, :ncell].reshape(voxel_out.shape))
    stride0 = int(voxel_out_stride[0])
    voxel_max_idx.copy_(torch.where(keep, flat + torch.arange(bs)[:, None] * stride0,
                                    torch.full_like(flat, -1)))


def voxel_maxpooling_cpu_backward(pcds_feat, pcds_ind, voxel_out, voxel_max_idx, grad_pcds_feat,
                                  grad_voxel_out, voxel_out_size, voxel_out_stride, output_size,
                                  scale_rate):
  bs, c = pcds_feat.shape[0], pcds_feat.shape[1]
  flat, keep = _cells(pcds_ind, output_size, scale_rate)
  vout = voxel_out.reshape(bs, c, -1)
  gout = grad_voxel_out.reshape(bs, c, -1)
  idx = flat[:, None, :].expand(bs, c, -1)
  at_max = torch.gather(vout, 2, idx) == pcds_feat[:, :, :, 0]
  g = torch.gather(gout, 2, idx)
  mask = at_max & keep[:, None, :]
  with torch.no_grad():
    grad_pcds_feat.copy_(torch.where(mask, g, torch.zeros_like(g))[..., None])


# ------------------------------------------------------------- multi-scale deformable attention

def ms_deform_attn_core(value, spatial_shapes, sampling_locations, attention_weights):
  """Pure-torch forward: (N, Lq, M*D). Same math as the CUDA im2col kernel."""
  n, s, m, d = value.shape
  _, lq, _, nl, p, _ = sampling_locations.shape
  shapes = [(int(h), int(w)) for h, w in spatial_shapes.tolist()]
  values = value.split([h * w for h, w in shapes], dim=1)
  grids = 2 * sampling_locations - 1
  sampled = []
  for lid, (h, w) in enumerate(shapes):
    v = values[lid].flatten(2).transpose(1, 2).reshape(n * m, d, h, w)
    g = grids[:, :, :, lid].transpose(1, 2).flatten(0, 1)           # (N*M, Lq, P, 2)
    sampled.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
  aw = attention_weights.transpose(1, 2).reshape(n * m, 1, lq, nl * p)
  out = (torch.stack(sampled, dim=-2).flatten(-2) * aw).sum(-1).view(n, m * d, lq)
  return out.transpose(1, 2).contiguous()


def ms_deform_attn_forward(value, spatial_shapes, level_start_index, sampling_loc, attn_weight,
                           im2col_step):
  with torch.no_grad():
    return ms_deform_attn_core(value, spatial_shapes, sampling_loc, attn_weight)


def ms_deform_attn_backward(value, spatial_shapes, level_start_index, sampling_loc, attn_weight,
                            grad_output, im2col_step):
  with torch.enable_grad():
    v = value.detach().requires_grad_(True)
    loc = sampling_loc.detach().requires_grad_(True)
    aw = attn_weight.detach().requires_grad_(True)
    out = ms_deform_attn_core(v, spatial_shapes, loc, aw)
    gv, gl, ga = torch.autograd.grad(out, (v, loc, aw), grad_output)
  return [gv, gl, ga]


# --------------------------------------------------------------------------------- install

def _cuda_unavailable(*_a, **_k):
  raise RuntimeError("torch_ext: CUDA kernels are not provided; run on CPU tensors")


def install() -> None:
  """Registers `point_deep`, `point_deep.cpu_kernel`, `point_deep.cuda_kernel` and
  `MultiScaleDeformableAttention` in sys.modules (idempotent)."""
  if "MultiScaleDeformableAttention" in sys.modules and "point_deep" in sys.modules:
    return
  pkg = types.ModuleType("point_deep")
  pkg.__path__ = []  # a package, so `import point_deep.cpu_kernel` resolves
  cpu = types.ModuleType("point_deep.cpu_kernel")
  cpu.voxel_maxpooling_cpu_forward = voxel_maxpooling_cpu_forward
  cpu.voxel_maxpooling_cpu_backward = voxel_maxpooling_cpu_backward
  cuda = types.ModuleType("point_deep.cuda_kernel")
  cuda.voxel_maxpooling_forward = _cuda_unavailable
  cuda.voxel_maxpooling_backward = _cuda_unavailable
  pkg.cpu_kernel, pkg.cuda_kernel = cpu, cuda
  msda = types.ModuleType("MultiScaleDeformableAttention")
  msda.ms_deform_attn_forward = ms_deform_attn_forward
  msda.ms_deform_attn_backward = ms_deform_attn_backward
  sys.modules.update({"point_deep": pkg, "point_deep.cpu_kernel": cpu,
                      "point_deep.cuda_kernel": cuda, "MultiScaleDeformableAttention": msda})
