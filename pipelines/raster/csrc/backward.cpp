// Backward compositing: the reverse walk, one gradient slot per (tile, Gaussian) entry, summed in rank order.

#include "rasterize.h"

using namespace sr;

namespace {

// Inputs of the per-tile backward (see ForwardTiles).
struct BackwardTiles {
  int W, H, ts, tiles_x, num_tiles, nc, slot_size;
  int64_t num_threads;
  const int64_t* toff;
  const int32_t *fg, *fs, *pl;
  const float *p2, *pc, *pdepth, *pe, *po, *pcol, *pT, *gc, *gd, *ga;
  float* ps;
  const int64_t* cstart;  // vector path: entry e's chunks are clist[cstart[e] .. cstart[e + 1])
  const int16_t* clist;
};

template <int TS>
void backward_tiles(const BackwardTiles& a) {
  const int W = a.W, H = a.H, tiles_x = a.tiles_x, num_tiles = a.num_tiles, nc = a.nc, slot_size = a.slot_size;
  const int ts = TS > 0 ? TS : a.ts;
  const int P = ts * ts;
  const int64_t num_threads = a.num_threads;
  const int64_t* toff = a.toff;
  const int32_t *fg = a.fg, *fs = a.fs, *pl = a.pl;
  const float *p2 = a.p2, *pc = a.pc, *pdepth = a.pdepth, *pe = a.pe, *po = a.po, *pcol = a.pcol, *pT = a.pT;
  const float *gc = a.gc, *gd = a.gd, *ga = a.ga;
  float* ps = a.ps;
#pragma omp parallel num_threads(num_threads)
  {
    FlushDenormals ftz;
    // the tile plus one dummy chunk from index P on (see forward_tiles), all zero there: last = 0 makes
    // a dummy chunk change nothing
    const int PS = P + kLanes;
    AlignedArray<float> T(PS), Tfin(PS), Sd(PS), gD(PS), gA(PS);
    AlignedArray<float> Sc(static_cast<size_t>(nc) * PS), gC(static_cast<size_t>(nc) * PS);
    AlignedArray<int32_t> last(PS);
    for (AlignedArray<float>* buf : {&T, &Tfin, &Sd, &gD, &gA, &Sc, &gC}) std::fill(buf->begin(), buf->end(), 0.0f);
    std::fill(last.begin(), last.end(), 0);
    std::vector<int32_t> row_last(ts + 1, 0);
    std::vector<ChunkJob> jobs(static_cast<size_t>(P / kLanes) + 4);
    AlignedArray<float> b_valid_(ts), b_Ti_(ts), b_w_(ts), b_inv_(ts), b_dalpha_(ts), b_alpha_(ts), b_gauss_(ts);
    float* b_valid = row<TS>(b_valid_.data());
    float* b_Ti = row<TS>(b_Ti_.data());
    float* b_w = row<TS>(b_w_.data());
    float* b_inv = row<TS>(b_inv_.data());
    float* b_dalpha = row<TS>(b_dalpha_.data());
    float* b_alpha = row<TS>(b_alpha_.data());
    float* b_gauss = row<TS>(b_gauss_.data());
    std::vector<float> dcol(nc);
    std::vector<vf8> acc_col(nc);
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < num_tiles; ++tile) {
      const int x0 = (tile % tiles_x) * ts, y0 = (tile / tiles_x) * ts;
      const int rows = std::min(ts, H - y0), cols = std::min(ts, W - x0);
      const int64_t s0 = toff[tile], count = toff[tile + 1] - s0;
      int32_t max_last = 0;
      for (int r = 0; r < ts; ++r) {
        row_last[r] = 0;
        for (int k = 0; k < ts; ++k) {
          const int p = r * ts + k;
          const bool inside = r < rows && k < cols;
          const int64_t pix = static_cast<int64_t>(y0 + r) * W + (x0 + k);
          T[p] = inside ? pT[pix] : 1.0f;
          Tfin[p] = T[p];
          Sd[p] = 0.0f;
          gD[p] = inside ? gd[pix] : 0.0f;
          gA[p] = inside ? ga[pix] : 0.0f;
          last[p] = inside ? pl[pix] : 0;
          for (int ch = 0; ch < nc; ++ch) {
            Sc[static_cast<size_t>(ch) * PS + p] = 0.0f;
            gC[static_cast<size_t>(ch) * PS + p] = inside ? gc[pix * nc + ch] : 0.0f;
          }
          row_last[r] = std::max(row_last[r], last[p]);
        }
        max_last = std::max(max_last, row_last[r]);
      }
      // entries no pixel reached get zero gradient
      for (int64_t j = max_last; j < count; ++j)
        std::fill(ps + static_cast<int64_t>(fs[s0 + j]) * slot_size,
                  ps + static_cast<int64_t>(fs[s0 + j] + 1) * slot_size, 0.0f);
      for (int64_t j = static_cast<int64_t>(max_last) - 1; j >= 0; --j) {
        const int32_t g = fg[s0 + j];
        float* slot = ps + static_cast<int64_t>(fs[s0 + j]) * slot_size;
        float d_mx = 0, d_my = 0, d_ca = 0, d_cb = 0, d_cc = 0, d_op = 0, d_z = 0;
        std::fill(dcol.begin(), dcol.end(), 0.0f);
        vf8 acc_mx = splat(0.0f), acc_my = acc_mx, acc_ca = acc_mx, acc_cb = acc_mx, acc_cc = acc_mx;
        vf8 acc_op = acc_mx, acc_z = acc_mx;
        std::fill(acc_col.begin(), acc_col.end(), acc_mx);
        const float ext = pe[3 * g + 1], ext_x = pe[3 * g], kq = pe[3 * g + 2];
        if (ext >= 0.0f) {
          const float mx = p2[2 * g], my = p2[2 * g + 1];
          const float ca = pc[3 * g], cb = pc[3 * g + 1], cc = pc[3 * g + 2];
          const float op = po[g], z = pdepth[g];
          const float* col = pcol + static_cast<int64_t>(g) * nc;
          const int r_lo = clamp_to_int(std::ceil(my - ext - kRowPad - 0.5f - y0), 0, rows);
          const int r_hi = clamp_to_int(std::floor(my + ext + kRowPad - 0.5f - y0), -1, rows - 1);
          // bounding columns that can reach the Gaussian (the rest have alpha < 1/255)
          const int c_lo = clamp_to_int(std::ceil(mx - ext_x - kRowPad - 0.5f - x0), 0, ts);
          const int c_hi = clamp_to_int(std::floor(mx + ext_x + kRowPad - 0.5f - x0), -1, ts - 1);
          const float mx_rel = (mx - 0.5f) - static_cast<float>(x0);
          const int32_t jj = static_cast<int32_t>(j);
          if constexpr (TS > 0 && TS % kLanes == 0) {
            // this entry's 8-pixel chunks, two per step (see forward_tiles); per chunk one fused pass:
            // T before this Gaussian, dL/dalpha (alpha, depth and colour parts), suffix sums, then
            // alpha -> opacity and power -> mean2d / conic, into lane accumulators in chunk order
            // the forward's chunk list of this entry (offsets in the tile; P: the dummy chunk, row ts)
            const int64_t c_begin = a.cstart[s0 + j];
            const int nj = static_cast<int>(a.cstart[s0 + j + 1] - c_begin);
            for (int q = 0; q < nj; ++q) {
              const int off = static_cast<uint16_t>(a.clist[c_begin + q]);
              const int r = off / ts, c0 = off - r * ts;
              jobs[q] = ChunkJob{off, r, static_cast<float>(x0 + c0), (static_cast<float>(y0 + r) + 0.5f) - my};
            }
            if (nj == 0) {  // the entry's rect touches the tile, its alpha >= 1/255 ellipse does not
              std::fill(slot, slot + slot_size, 0.0f);
              continue;
            }
            const vf8 zero = splat(0.0f);
            for (int q = 0; q < nj; q += 2) {
              const ChunkJob* cj = jobs.data() + q;
              vi8 reached[2];
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) reached[u] = splat_i(jj) < vload_i(last.data() + cj[u].off);
              if (count_true(reached[0] | reached[1]) == 0) continue;  // no pixel here reached this entry
              vf8 dx[2], alpha[2], gauss[2], inv[2], t_i[2], w_valid[2], dalpha[2], sd_new[2], t_new[2];
              vi8 valid[2];
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) {
                const int off = cj[u].off;
                const float dy = cj[u].dy;
                const float dy_term = cc * dy * dy;
                dx[u] = ((kLaneIndex + cj[u].x) + 0.5f) - mx;
                const vf8 power = -0.5f * (ca * dx[u] * dx[u] + dy_term) - cb * dx[u] * dy;
                gauss[u] = exp_nonpositive(vmin(vmax(power, splat(kPowerFloor)), zero));
                alpha[u] = vmin(splat(kAlphaMax), op * gauss[u]);
                valid[u] = reached[u] & (power <= zero) & (alpha[u] >= splat(kAlphaMin));
                inv[u] = 1.0f / (1.0f - alpha[u]);
                const vf8 t_cur = vload(T.data() + off);
                t_i[u] = t_cur * inv[u];
                const vf8 w = alpha[u] * t_i[u];
                const vf8 gd_v = vload(gD.data() + off), sd_v = vload(Sd.data() + off);
                dalpha[u] = vload(gA.data() + off) * vload(Tfin.data() + off) * inv[u] +
                            gd_v * (t_i[u] * z - sd_v * inv[u]);
                w_valid[u] = valid[u] ? w : zero;
                acc_z += w_valid[u] * gd_v;
                sd_new[u] = sd_v + w_valid[u] * z;
                t_new[u] = valid[u] ? t_i[u] : t_cur;
              }
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) {
                vstore(Sd.data() + cj[u].off, sd_new[u]);
                vstore(T.data() + cj[u].off, t_new[u]);
              }
              for (int ch = 0; ch < nc; ++ch) {
                const float cv = col[ch];
                const float* Gc = gC.data() + static_cast<size_t>(ch) * PS;
                float* Scp = Sc.data() + static_cast<size_t>(ch) * PS;
                vf8 gc_v[2], sc_v[2];
#pragma GCC unroll 2
                for (int u = 0; u < 2; ++u) {
                  gc_v[u] = vload(Gc + cj[u].off);
                  sc_v[u] = vload(Scp + cj[u].off);
                }
#pragma GCC unroll 2
                for (int u = 0; u < 2; ++u) {
                  dalpha[u] += gc_v[u] * (t_i[u] * cv - sc_v[u] * inv[u]);
                  acc_col[ch] += w_valid[u] * gc_v[u];
                  vstore(Scp + cj[u].off, sc_v[u] + w_valid[u] * cv);
                }
              }
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) {
                const float dy = cj[u].dy;
                const vi8 live_grad = valid[u] & (op * gauss[u] <= splat(kAlphaMax));
                const vf8 da = live_grad ? dalpha[u] : zero;
                const vf8 dpower = da * alpha[u];
                acc_op += da * gauss[u];
                acc_mx += dpower * (ca * dx[u] + cb * dy);
                acc_my += dpower * (cc * dy + cb * dx[u]);
                acc_ca += -0.5f * dpower * dx[u] * dx[u];
                acc_cc += -0.5f * dpower * dy * dy;
                acc_cb += -dpower * dx[u] * dy;
              }
            }
          } else {
            for (int r = r_lo; r <= r_hi; ++r) {
              if (row_last[r] <= jj) continue;
              const float dy = (static_cast<float>(y0 + r) + 0.5f) - my;
              float* Tr = row<TS>(T.data() + r * ts);
              const float* Tfr = row<TS>(Tfin.data() + r * ts);
              float* Sdr = row<TS>(Sd.data() + r * ts);
              const float* gDr = row<TS>(gD.data() + r * ts);
              const float* gAr = row<TS>(gA.data() + r * ts);
              const int32_t* lastr = row<TS>(last.data() + r * ts);
              {
                int nvalid = 0;
                // pass 1 (vectorised): the same alpha as the forward, T before this Gaussian, the
                // depth/alpha part of dL/dalpha, depth suffix sums
#pragma omp simd reduction(+ : nvalid, d_z)
                for (int k = 0; k < ts; ++k) {
                  const float dx = (static_cast<float>(x0 + k) + 0.5f) - mx;
                  const float power = -0.5f * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
                  const float gauss = exp_nonpositive(std::min(std::max(power, kPowerFloor), 0.0f));
                  const float alpha = std::min(kAlphaMax, op * gauss);
                  const bool valid = (jj < lastr[k]) & (power <= 0.0f) & (alpha >= kAlphaMin);
                  const float inv = 1.0f / (1.0f - alpha);
                  const float t_i = Tr[k] * inv;
                  const float w = alpha * t_i;
                  const float dalpha = gAr[k] * Tfr[k] * inv + gDr[k] * (t_i * z - Sdr[k] * inv);
                  d_z += valid ? w * gDr[k] : 0.0f;
                  Sdr[k] += valid ? w * z : 0.0f;
                  Tr[k] = valid ? t_i : Tr[k];
                  b_valid[k] = valid ? 1.0f : 0.0f;
                  b_Ti[k] = t_i;
                  b_w[k] = w;
                  b_inv[k] = inv;
                  b_dalpha[k] = dalpha;
                  b_alpha[k] = alpha;
                  b_gauss[k] = gauss;
                  nvalid += valid ? 1 : 0;
                }
                if (nvalid == 0) continue;
                // pass 2 (vectorised per channel): colour part of dL/dalpha, dL/dc, colour suffix sums
                for (int ch = 0; ch < nc; ++ch) {
                  const float cv = col[ch];
                  const float* gCr = row<TS>(gC.data() + static_cast<size_t>(ch) * PS + r * ts);
                  float* Scr = row<TS>(Sc.data() + static_cast<size_t>(ch) * PS + r * ts);
                  float dc = 0.0f;
#pragma omp simd reduction(+ : dc)
                  for (int k = 0; k < ts; ++k) {
                    const bool valid = b_valid[k] != 0.0f;
                    b_dalpha[k] += gCr[k] * (b_Ti[k] * cv - Scr[k] * b_inv[k]);
                    const float w = valid ? b_w[k] : 0.0f;
                    dc += w * gCr[k];
                    Scr[k] += w * cv;
                  }
                  dcol[ch] += dc;
                }
                // pass 3 (vectorised): alpha -> opacity, power -> mean2d, conic
#pragma omp simd reduction(+ : d_mx, d_my, d_ca, d_cb, d_cc, d_op)
                for (int k = 0; k < ts; ++k) {
                  const float dx = (static_cast<float>(x0 + k) + 0.5f) - mx;
                  const bool live_grad = (b_valid[k] != 0.0f) & (op * b_gauss[k] <= kAlphaMax);
                  const float dalpha = live_grad ? b_dalpha[k] : 0.0f;
                  const float dpower = dalpha * b_alpha[k];
                  d_op += dalpha * b_gauss[k];
                  d_mx += dpower * (ca * dx + cb * dy);
                  d_my += dpower * (cc * dy + cb * dx);
                  d_ca += -0.5f * dpower * dx * dx;
                  d_cc += -0.5f * dpower * dy * dy;
                  d_cb += -dpower * dx * dy;
                }
              }
            }
          }
        }
        if constexpr (TS > 0 && TS % kLanes == 0) {
          // all lane sums of this entry at once, eight accumulators per transposing reduction
          vf8 group[kLanes] = {acc_mx, acc_my, acc_ca, acc_cb, acc_cc, acc_op, acc_z,
                               nc > 0 ? acc_col[0] : splat(0.0f)};
          const vf8 first = lane_sums8(group);
          std::memcpy(slot, &first, sizeof(first));
          for (int ch0 = 1; ch0 < nc; ch0 += kLanes) {
            const int n_here = std::min(kLanes, nc - ch0);
            for (int q = 0; q < kLanes; ++q) group[q] = q < n_here ? acc_col[ch0 + q] : splat(0.0f);
            const vf8 sums = lane_sums8(group);
            std::memcpy(slot + kSlotBase + ch0, &sums, sizeof(float) * n_here);
          }
        } else {
          slot[0] = d_mx;
          slot[1] = d_my;
          slot[2] = d_ca;
          slot[3] = d_cb;
          slot[4] = d_cc;
          slot[5] = d_op;
          slot[6] = d_z;
          for (int ch = 0; ch < nc; ++ch) slot[kSlotBase + ch] = dcol[ch];
        }
      }
    }
  }

}

}  // namespace

// ---------------------------------------------------------------------------------------------------
// Backward compositing

std::vector<at::Tensor> rasterize_backward(at::Tensor means2d, at::Tensor conics, at::Tensor depths,
                                              at::Tensor row_extent, at::Tensor opacities,
                                              at::Tensor colors, at::Tensor final_T,
                                              at::Tensor last_entry, at::Tensor tile_offsets,
                                              at::Tensor flat_gid, at::Tensor flat_src,
                                              at::Tensor depth_order, at::Tensor gauss_offsets,
                                              at::Tensor grad_color, at::Tensor grad_depth,
                                              at::Tensor grad_alpha, at::Tensor chunk_start,
                                              at::Tensor chunk_list, int64_t tile_size, int64_t num_threads) {
  check_cpu_float(grad_color, "grad_color");
  check_cpu_float(grad_depth, "grad_depth");
  check_cpu_float(grad_alpha, "grad_alpha");
  const int64_t n = means2d.size(0);
  const int nc = static_cast<int>(colors.size(1));
  const int H = static_cast<int>(final_T.size(0)), W = static_cast<int>(final_T.size(1));
  const int ts = static_cast<int>(tile_size);
  const int tiles_x = (W + ts - 1) / ts, tiles_y = (H + ts - 1) / ts;
  const int num_tiles = tiles_x * tiles_y;
  const int slot_size = kSlotBase + nc;
  const int64_t m = flat_gid.size(0);
  auto f32 = colors.options();
  auto slots = at::empty({m, slot_size}, f32);
  float* ps = slots.data_ptr<float>();

  const float* p2 = means2d.data_ptr<float>();
  const float* pc = conics.data_ptr<float>();
  const float* pdepth = depths.data_ptr<float>();
  const float* pe = row_extent.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  const float* pcol = colors.data_ptr<float>();
  const float* pT = final_T.data_ptr<float>();
  const int32_t* pl = last_entry.data_ptr<int32_t>();
  const int64_t* toff = tile_offsets.data_ptr<int64_t>();
  const int32_t* fg = flat_gid.data_ptr<int32_t>();
  const int32_t* fs = flat_src.data_ptr<int32_t>();
  const float* gc = grad_color.data_ptr<float>();
  const float* gd = grad_depth.data_ptr<float>();
  const float* ga = grad_alpha.data_ptr<float>();

  TORCH_CHECK(chunk_start.numel() == m + 1 && chunk_start.scalar_type() == at::kLong &&
                  chunk_list.scalar_type() == at::kShort,
              "chunk_start / chunk_list must be rasterize_forward's");
  const BackwardTiles bwd_args{W, H, ts, tiles_x, num_tiles, nc, slot_size, num_threads, toff, fg, fs, pl,
                               p2, pc, pdepth, pe, po, pcol, pT, gc, gd, ga, ps,
                               chunk_start.data_ptr<int64_t>(), chunk_list.data_ptr<int16_t>()};
  switch (ts) {
    case 8: backward_tiles<8>(bwd_args); break;
    case 16: backward_tiles<16>(bwd_args); break;
    case 32: backward_tiles<32>(bwd_args); break;
    default: backward_tiles<0>(bwd_args); break;
  }

  // per-Gaussian sums of the entry slots (each Gaussian's entries are contiguous in rank order)
  auto d_means2d = at::zeros({n, 2}, f32);
  auto d_conics = at::zeros({n, 3}, f32);
  auto d_opacities = at::zeros({n}, f32);
  auto d_depths = at::zeros({n}, f32);
  auto d_colors = at::zeros({n, nc}, f32);
  const int32_t* ord = depth_order.data_ptr<int32_t>();
  const int64_t* goff = gauss_offsets.data_ptr<int64_t>();
  const int64_t nv = depth_order.size(0);
  float* dm = d_means2d.data_ptr<float>();
  float* dcn = d_conics.data_ptr<float>();
  float* dop = d_opacities.data_ptr<float>();
  float* ddp = d_depths.data_ptr<float>();
  float* dcl = d_colors.data_ptr<float>();
#pragma omp parallel num_threads(num_threads) if (nv >= kMinParallelItems)
  {
  std::vector<float> sum(slot_size);
#pragma omp for schedule(static)
  for (int64_t r = 0; r < nv; ++r) {
    const int64_t g = ord[r];
    std::fill(sum.begin(), sum.end(), 0.0f);
    for (int64_t e = goff[r]; e < goff[r + 1]; ++e) {
      const float* slot = ps + e * slot_size;
      for (int q = 0; q < slot_size; ++q) sum[q] += slot[q];
    }
    dm[2 * g] = sum[0];
    dm[2 * g + 1] = sum[1];
    dcn[3 * g] = sum[2];
    dcn[3 * g + 1] = sum[3];
    dcn[3 * g + 2] = sum[4];
    dop[g] = sum[5];
    ddp[g] = sum[6];
    for (int ch = 0; ch < nc; ++ch) dcl[g * nc + ch] = sum[kSlotBase + ch];
  }
  }
  return {d_means2d, d_conics, d_opacities, d_depths, d_colors};
}
