// Forward compositing: binning (radix sort by depth, stable counting sort by tile), then one tile per task.

#include "rasterize.h"

using namespace sr;

namespace {

// Inputs of the per-tile forward, bundled so that the tile loop can be instantiated per tile size.
struct ForwardTiles {
  int W, H, ts, tiles_x, num_tiles, nc;
  int64_t num_threads;
  const int64_t* toff;
  const int32_t* fg;
  const float *p2, *pc, *pe, *po, *pcol, *pdepth;
  float *oc, *od, *oa, *oT;
  int32_t* ol;
  // vector path: each entry's chunk list, kept for the backward (see rasterize_forward)
  int64_t* ccount;                            // [entries] chunks of each entry (0: none, pre-zeroed)
  std::vector<std::vector<uint16_t>>* tbuf;   // per thread: the chunk offsets of its tiles, in order
  int64_t* tile_src;                          // [tiles, 2]: thread and start in its tbuf
};

// TS > 0 fixes the tile size at compile time, so that the row loops have a constant trip count and
// vectorise without a scalar remainder; TS == 0 is the generic fallback.
template <int TS>
int64_t forward_tiles(const ForwardTiles& a) {
  const int W = a.W, H = a.H, tiles_x = a.tiles_x, num_tiles = a.num_tiles, nc = a.nc;
  const int ts = TS > 0 ? TS : a.ts;
  const int P = ts * ts;
  const int64_t num_threads = a.num_threads;
  const int64_t* toff = a.toff;
  const int32_t* fg = a.fg;
  const float *p2 = a.p2, *pc = a.pc, *pe = a.pe, *po = a.po, *pcol = a.pcol, *pdepth = a.pdepth;
  float *oc = a.oc, *od = a.od, *oa = a.oa, *oT = a.oT;
  int32_t* ol = a.ol;
  int64_t n_contrib = 0;
#pragma omp parallel num_threads(num_threads) reduction(+ : n_contrib)
  {
    FlushDenormals ftz;
    // every per-pixel buffer holds the tile plus one dummy chunk (index P on, never written out) that
    // pads an odd chunk list; its live = 0, so a dummy chunk changes nothing
    const int PS = P + kLanes;
    AlignedArray<float> T(PS), D(PS), live(PS), acc(static_cast<size_t>(nc) * PS), weight(ts);
    AlignedArray<int32_t> last(PS);
    std::fill(T.begin(), T.end(), 0.0f);
    std::fill(D.begin(), D.end(), 0.0f);
    std::fill(live.begin(), live.end(), 0.0f);
    std::fill(last.begin(), last.end(), 0);
    std::vector<int32_t> row_alive(ts + 1, 0);  // [ts]: the dummy chunk's row
    // this thread's chunk buffer, moved out of the shared array while it grows (the vector headers of
    // neighbouring threads share a cache line: pushing through them directly cost 0.7 ms at 20k)
    const int tid = omp_get_thread_num();
    std::vector<uint16_t> my_chunks;
    my_chunks.swap((*a.tbuf)[tid]);
    my_chunks.clear();
    std::vector<ChunkJob> jobs(static_cast<size_t>(P / kLanes) + 4);
#pragma omp for schedule(dynamic, 1)
    for (int tile = 0; tile < num_tiles; ++tile) {
      const int x0 = (tile % tiles_x) * ts, y0 = (tile / tiles_x) * ts;
      const int rows = std::min(ts, H - y0), cols = std::min(ts, W - x0);
      const int64_t s0 = toff[tile], count = toff[tile + 1] - s0;
      for (int r = 0; r < ts; ++r) {
        row_alive[r] = r < rows ? cols : 0;
        for (int k = 0; k < ts; ++k) {
          const int p = r * ts + k;
          T[p] = 1.0f;
          D[p] = 0.0f;
          live[p] = (r < rows && k < cols) ? 1.0f : 0.0f;
          last[p] = static_cast<int32_t>(count);
        }
      }
      std::fill(acc.begin(), acc.end(), 0.0f);
      a.tile_src[2 * tile] = tid;
      a.tile_src[2 * tile + 1] = static_cast<int64_t>(my_chunks.size());
      int tile_alive = rows * cols;
      for (int64_t j = 0; j < count && tile_alive > 0; ++j) {
        const int32_t g = fg[s0 + j];
        const float ext = pe[3 * g + 1], ext_x = pe[3 * g], kq = pe[3 * g + 2];
        if (ext < 0.0f) continue;
        const float mx = p2[2 * g], my = p2[2 * g + 1];
        const float ca = pc[3 * g], cb = pc[3 * g + 1], cc = pc[3 * g + 2];
        const float op = po[g], z = pdepth[g];
        const int r_lo = clamp_to_int(std::ceil(my - ext - kRowPad - 0.5f - y0), 0, rows);
        const int r_hi = clamp_to_int(std::floor(my + ext + kRowPad - 0.5f - y0), -1, rows - 1);
        // bounding columns that can reach the Gaussian (the rest have alpha < 1/255)
        const int c_lo = clamp_to_int(std::ceil(mx - ext_x - kRowPad - 0.5f - x0), 0, ts);
        const int c_hi = clamp_to_int(std::floor(mx + ext_x + kRowPad - 0.5f - x0), -1, ts - 1);
        const float mx_rel = (mx - 0.5f) - static_cast<float>(x0);
        const float* col = pcol + static_cast<int64_t>(g) * nc;
        if constexpr (TS > 0 && TS % kLanes == 0) {
          // this entry's 8-pixel chunks (each row's chord, see row_chord), then two chunks per step:
          // they are disjoint, so all loads may precede the stores and the two exp chains can overlap
          // (measured on a 2-core AVX2 machine: within noise of one chunk per step, not slower)
          const int nj = collect_chunks(jobs.data(), r_lo, r_hi, row_alive.data(), 0, y0, my, mx_rel, ca, cb,
                                        cc, kq, c_lo, c_hi, x0, ts, P);
          // kept for the backward: it reaches no pixel outside these chunks (a pixel it reaches was
          // still live here, so its row was listed)
          a.ccount[s0 + j] = nj;
          for (int q = 0; q < nj; ++q) my_chunks.push_back(static_cast<uint16_t>(jobs[q].off));
          const int32_t jj = static_cast<int32_t>(j);
          const vf8 zero = splat(0.0f);
          for (int q = 0; q < nj; q += 2) {
            const ChunkJob* cj = jobs.data() + q;
            vf8 live_v[2];
            vi8 alive[2];
#pragma GCC unroll 2
            for (int u = 0; u < 2; ++u) {
              live_v[u] = vload(live.data() + cj[u].off);
              alive[u] = live_v[u] != zero;
            }
            if (count_true(alive[0] | alive[1]) == 0) continue;  // every pixel here has stopped
            vf8 w[2], t_new[2], d_new[2];
            vi8 stop[2], inc[2], last_new[2];
#pragma GCC unroll 2
            for (int u = 0; u < 2; ++u) {
              const int off = cj[u].off;
              const float dy = cj[u].dy;
              const float dy_term = cc * dy * dy;
              const vf8 dx = ((kLaneIndex + cj[u].x) + 0.5f) - mx;
              const vf8 power = -0.5f * (ca * dx * dx + dy_term) - cb * dx * dy;
              const vf8 gauss = exp_nonpositive(vmin(vmax(power, splat(kPowerFloor)), zero));
              const vf8 alpha = vmin(splat(kAlphaMax), op * gauss);
              const vi8 valid = (power <= zero) & (alpha >= splat(kAlphaMin)) & alive[u];
              const vf8 t_cur = vload(T.data() + off);
              const vf8 t_next = t_cur * (1.0f - alpha);
              stop[u] = valid & (t_next < splat(kTransMin));
              inc[u] = valid & ~stop[u];
              w[u] = inc[u] ? alpha * t_cur : zero;
              d_new[u] = vload(D.data() + off) + w[u] * z;
              t_new[u] = inc[u] ? t_next : t_cur;
              last_new[u] = stop[u] ? splat_i(jj) : vload_i(last.data() + off);
            }
#pragma GCC unroll 2
            for (int u = 0; u < 2; ++u) {
              const int off = cj[u].off;
              vstore(D.data() + off, d_new[u]);
              vstore(T.data() + off, t_new[u]);
              vstore(live.data() + off, stop[u] ? zero : live_v[u]);
              vstore_i(last.data() + off, last_new[u]);
            }
            for (int ch = 0; ch < nc; ++ch) {
              float* Ac = acc.data() + static_cast<size_t>(ch) * PS;
              const float cv = col[ch];
#pragma GCC unroll 2
              for (int u = 0; u < 2; ++u) vstore(Ac + cj[u].off, vload(Ac + cj[u].off) + w[u] * cv);
            }
#pragma GCC unroll 2
            for (int u = 0; u < 2; ++u) {
              const int nstop = count_true(stop[u]);
              row_alive[cj[u].row] -= nstop;
              tile_alive -= nstop;
              n_contrib += count_true(inc[u]);
            }
          }
          continue;
        }
        for (int r = r_lo; r <= r_hi; ++r) {
          if (row_alive[r] == 0) continue;
          const float dy = (static_cast<float>(y0 + r) + 0.5f) - my;
          float* Tr = row<TS>(T.data() + r * ts);
          float* Dr = row<TS>(D.data() + r * ts);
          float* Lr = row<TS>(live.data() + r * ts);
          int32_t* lastr = row<TS>(last.data() + r * ts);
          float* wr = row<TS>(weight.data());
          const int32_t jj = static_cast<int32_t>(j);
          int nstop = 0, ninc = 0;
          {
            // generic tile size: the same maths, one pixel at a time
          #pragma omp simd reduction(+ : nstop, ninc)
            for (int k = 0; k < ts; ++k) {
              const float dx = (static_cast<float>(x0 + k) + 0.5f) - mx;
              const float power = -0.5f * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
              const float gauss = exp_nonpositive(std::min(std::max(power, kPowerFloor), 0.0f));
              const float alpha = std::min(kAlphaMax, op * gauss);
              const bool valid = (power <= 0.0f) & (alpha >= kAlphaMin) & (Lr[k] != 0.0f);
              const float t_next = Tr[k] * (1.0f - alpha);
              const bool stop = valid & (t_next < kTransMin);
              const bool inc = valid & !stop;
              const float w = inc ? alpha * Tr[k] : 0.0f;
              Dr[k] += w * z;
              Tr[k] = inc ? t_next : Tr[k];
              Lr[k] = stop ? 0.0f : Lr[k];
              lastr[k] = stop ? jj : lastr[k];
              wr[k] = w;
              nstop += stop ? 1 : 0;
              ninc += inc ? 1 : 0;
            }
            if (ninc > 0) {
              for (int ch = 0; ch < nc; ++ch) {
                float* Ar = row<TS>(acc.data() + static_cast<size_t>(ch) * PS + r * ts);
                const float cv = col[ch];
#pragma omp simd
                for (int k = 0; k < ts; ++k) Ar[k] += wr[k] * cv;
              }
            }
          }
          n_contrib += ninc;
          row_alive[r] -= nstop;
          tile_alive -= nstop;
        }
      }
      for (int r = 0; r < rows; ++r) {
        for (int k = 0; k < cols; ++k) {
          const int p = r * ts + k;
          const int64_t pix = static_cast<int64_t>(y0 + r) * W + (x0 + k);
          od[pix] = D[p];
          oa[pix] = 1.0f - T[p];
          oT[pix] = T[p];
          ol[pix] = last[p];
          for (int ch = 0; ch < nc; ++ch) oc[pix * nc + ch] = acc[static_cast<size_t>(ch) * PS + p];
        }
      }
    }
    (*a.tbuf)[tid].swap(my_chunks);
  }
  return n_contrib;
}

}  // namespace

// ---------------------------------------------------------------------------------------------------
// Forward compositing

std::vector<at::Tensor> rasterize_forward(at::Tensor means2d, at::Tensor conics, at::Tensor depths,
                                             at::Tensor radii, at::Tensor rects, at::Tensor row_extent,
                                             at::Tensor opacities, at::Tensor colors, int64_t width,
                                             int64_t height, int64_t tile_size, int64_t num_threads) {
  check_cpu_float(means2d, "means2d");
  check_cpu_float(conics, "conics");
  check_cpu_float(depths, "depths");
  check_cpu_float(row_extent, "row_extent");
  check_cpu_float(opacities, "opacities");
  check_cpu_float(colors, "colors");
  const int64_t n = means2d.size(0);
  const int nc = static_cast<int>(colors.size(1));
  const int ts = static_cast<int>(tile_size);
  const int W = static_cast<int>(width), H = static_cast<int>(height);
  const int tiles_x = (W + ts - 1) / ts, tiles_y = (H + ts - 1) / ts;
  const int num_tiles = tiles_x * tiles_y;
  const int32_t* pr = radii.data_ptr<int32_t>();
  const int32_t* prect = rects.data_ptr<int32_t>();
  const float* pdepth = depths.data_ptr<float>();

  // --- binning: visible Gaussians by depth (stable, ties by index), entries in that order, then a
  // stable counting sort by tile, so each tile's list is front to back.
  std::vector<int32_t> order;
  std::vector<uint32_t> keys;
  order.reserve(n);
  keys.reserve(n);
  for (int64_t i = 0; i < n; ++i) {
    if (pr[i] > 0) {
      order.push_back(static_cast<int32_t>(i));
      uint32_t bits;
      std::memcpy(&bits, pdepth + i, sizeof(bits));
      keys.push_back(bits);
    }
  }
  radix_sort_by_key(keys, order);
  const int64_t nv = static_cast<int64_t>(order.size());
  auto i64 = at::TensorOptions().dtype(at::kLong);
  auto i32 = at::TensorOptions().dtype(at::kInt);
  auto gauss_offsets = at::empty({nv + 1}, i64);  // entries of depth rank r: [off[r], off[r + 1])
  int64_t* goff = gauss_offsets.data_ptr<int64_t>();
  goff[0] = 0;
  for (int64_t r = 0; r < nv; ++r) {
    const int32_t* rc = prect + 4 * order[r];
    goff[r + 1] = goff[r] + static_cast<int64_t>(rc[1] - rc[0]) * (rc[3] - rc[2]);
  }
  const int64_t m = goff[nv];
  std::vector<int32_t> entry_tile(m);
#pragma omp parallel for schedule(static) num_threads(num_threads) if (nv >= kMinParallelItems)
  for (int64_t r = 0; r < nv; ++r) {
    const int32_t* rc = prect + 4 * order[r];
    int64_t e = goff[r];
    for (int ty = rc[2]; ty < rc[3]; ++ty)
      for (int tx = rc[0]; tx < rc[1]; ++tx) entry_tile[e++] = ty * tiles_x + tx;
  }
  auto tile_offsets = at::zeros({num_tiles + 1}, i64);
  int64_t* toff = tile_offsets.data_ptr<int64_t>();
  for (int64_t e = 0; e < m; ++e) ++toff[entry_tile[e] + 1];
  for (int t = 0; t < num_tiles; ++t) toff[t + 1] += toff[t];
  auto flat_gid = at::empty({m}, i32);  // gaussian of each tile-sorted entry
  auto flat_src = at::empty({m}, i32);  // its index in rank order (= gradient slot)
  auto depth_order = at::from_blob(order.data(), {nv}, i32).clone();
  {
    int32_t* fg = flat_gid.data_ptr<int32_t>();
    int32_t* fs = flat_src.data_ptr<int32_t>();
    std::vector<int64_t> cursor(toff, toff + num_tiles);
    for (int64_t r = 0; r < nv; ++r) {
      for (int64_t e = goff[r]; e < goff[r + 1]; ++e) {
        const int64_t dst = cursor[entry_tile[e]]++;
        fg[dst] = order[r];
        fs[dst] = static_cast<int32_t>(e);
      }
    }
  }

  // --- compositing, one tile per task
  auto f32 = colors.options();
  auto out_color = at::empty({H, W, nc}, f32);
  auto out_depth = at::empty({H, W}, f32);
  auto out_alpha = at::empty({H, W}, f32);
  auto final_T = at::empty({H, W}, f32);
  auto last_entry = at::empty({H, W}, i32);  // per pixel: tile-list index it stopped at (excluded)
  int64_t n_contrib = 0;
  const float* p2 = means2d.data_ptr<float>();
  const float* pc = conics.data_ptr<float>();
  const float* pe = row_extent.data_ptr<float>();
  const float* po = opacities.data_ptr<float>();
  const float* pcol = colors.data_ptr<float>();
  const int32_t* fg = flat_gid.data_ptr<int32_t>();
  float* oc = out_color.data_ptr<float>();
  float* od = out_depth.data_ptr<float>();
  float* oa = out_alpha.data_ptr<float>();
  float* oT = final_T.data_ptr<float>();
  int32_t* ol = last_entry.data_ptr<int32_t>();
  // the per-thread chunk buffers live on between calls, so that their capacity is reused (measured: no
  // clear difference to fresh ones at 20k); calls hold the GIL, the mutex guards callers that do not
  static std::mutex tbuf_mutex;
  static std::vector<std::vector<uint16_t>> tbuf;
  std::lock_guard<std::mutex> tbuf_lock(tbuf_mutex);
  if (tbuf.size() < static_cast<size_t>(std::max<int64_t>(num_threads, 1)))
    tbuf.resize(static_cast<size_t>(std::max<int64_t>(num_threads, 1)));
  auto chunk_start = at::zeros({m + 1}, i64);  // counts at [e + 1] first, then their prefix sums
  int64_t* cs = chunk_start.data_ptr<int64_t>();
  std::vector<int64_t> tile_src(2 * static_cast<size_t>(num_tiles), 0);
  const ForwardTiles fwd_args{W, H, ts, tiles_x, num_tiles, nc, num_threads, toff, fg,
                              p2, pc, pe, po, pcol, pdepth, oc, od, oa, oT, ol,
                              cs + 1, &tbuf, tile_src.data()};
  switch (ts) {
    case 8: n_contrib = forward_tiles<8>(fwd_args); break;
    case 16: n_contrib = forward_tiles<16>(fwd_args); break;
    case 32: n_contrib = forward_tiles<32>(fwd_args); break;
    default: n_contrib = forward_tiles<0>(fwd_args); break;
  }
  auto contrib = at::full({1}, n_contrib, i64);
  // the entries' chunk lists (vector path; empty otherwise), concatenated in entry order, for the backward
  for (int64_t e = 0; e < m; ++e) cs[e + 1] += cs[e];
  auto chunk_list = at::empty({cs[m]}, at::TensorOptions().dtype(at::kShort));
  int16_t* cl = chunk_list.data_ptr<int16_t>();
#pragma omp parallel for schedule(static) num_threads(num_threads) if (m >= kMinParallelItems)
  for (int tile = 0; tile < num_tiles; ++tile) {
    const int64_t begin = cs[toff[tile]], len = cs[toff[tile + 1]] - begin;
    if (len > 0)
      std::memcpy(cl + begin, tbuf[tile_src[2 * tile]].data() + tile_src[2 * tile + 1], sizeof(int16_t) * len);
  }
  return {out_color, out_depth, out_alpha, final_T, last_entry, tile_offsets, flat_gid,
          flat_src,  depth_order, gauss_offsets, contrib, chunk_start, chunk_list};
}
