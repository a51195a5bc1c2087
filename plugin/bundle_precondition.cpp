#include "bundle_precondition.h"

#include "simd_clones.h"

#include <cblas.h>
#include <lapacke.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <string>

using namespace LAMMPS_NS;

namespace {

// The banded solves A_m u = r of every local mode m at once, x and y alike: rows of `p` are the
// (layer, component) pairs 2 i + c, columns the nm local modes; the factors of A_m = L L^T are
// rows i of d (1 / L_ii), l1 (L_{i,i-1}) and l2 (L_{i,i-2}), a column per mode. The recurrences run
// along the layers, the arithmetic of one step across the modes (vectorised)
LMPBUNDLE_SIMD_CLONES
void banded_solves(double *__restrict p, const double *__restrict d, const double *__restrict l1,
                   const double *__restrict l2, int nv, int nm)
{
  const size_t w = (size_t) nm;
  for (int i = 0; i < nv; ++i) {
    const double *di = d + i * w, *a1 = l1 + i * w, *a2 = l2 + i * w;
    for (int c = 0; c < 2; ++c) {
      double *row = p + (2 * (size_t) i + c) * w;
      if (i >= 2) {
        const double *r1 = row - 2 * w, *r2 = row - 4 * w;
#pragma omp simd
        for (size_t q = 0; q < w; ++q) row[q] = (row[q] - a1[q] * r1[q] - a2[q] * r2[q]) * di[q];
      } else if (i == 1) {
        const double *r1 = row - 2 * w;
#pragma omp simd
        for (size_t q = 0; q < w; ++q) row[q] = (row[q] - a1[q] * r1[q]) * di[q];
      } else {
#pragma omp simd
        for (size_t q = 0; q < w; ++q) row[q] *= di[q];
      }
    }
  }
  for (int i = nv - 1; i >= 0; --i) {
    const double *di = d + i * w;
    const double *b1 = i + 1 < nv ? l1 + (i + 1) * w : nullptr, *b2 = i + 2 < nv ? l2 + (i + 2) * w : nullptr;
    for (int c = 0; c < 2; ++c) {
      double *row = p + (2 * (size_t) i + c) * w;
      if (b2) {
        const double *r1 = row + 2 * w, *r2 = row + 4 * w;
#pragma omp simd
        for (size_t q = 0; q < w; ++q) row[q] = (row[q] - b1[q] * r1[q] - b2[q] * r2[q]) * di[q];
      } else if (b1) {
        const double *r1 = row + 2 * w;
#pragma omp simd
        for (size_t q = 0; q < w; ++q) row[q] = (row[q] - b1[q] * r1[q]) * di[q];
      } else {
#pragma omp simd
        for (size_t q = 0; q < w; ++q) row[q] *= di[q];
      }
    }
  }
}

}    // namespace

StraightBundlePreconditioner::StraightBundlePreconditioner(MPI_Comm world_, const LayerBlocks &blocks_,
                                                           const std::vector<int> &nbr_start,
                                                           const std::vector<int> &nbr_list,
                                                           const std::vector<double> &weight, double eps,
                                                           double shift) :
    world(world_), blocks(blocks_)
{
  const int nf = blocks.nfil, nv = blocks.nlayer, np = blocks.nprocs;
  // OpenBLAS's idle threads would spin on the cores the ranks compute on
  scipy_openblas_set_num_threads(1);

  // H = (eps/2) C^-1/2 G C^-1/2 + shift C^-1 = U diag(mu) U^T (every rank the same: the same
  // input on the same library)
  std::vector<double> H((size_t) nf * nf, 0.0), w(nf), cis(nf);
  for (int i = 0; i < nf; ++i) cis[i] = 1.0 / std::sqrt(weight[i]);
  for (int i = 0; i < nf; ++i) {
    for (int k = nbr_start[i]; k < nbr_start[i + 1]; ++k) {
      const int j = nbr_list[k];
      H[(size_t) i * nf + j] -= 0.5 * eps * cis[i] * cis[j];
      H[(size_t) i * nf + i] += 0.5 * eps * cis[i] * cis[i];
    }
    H[(size_t) i * nf + i] += shift * cis[i] * cis[i];
  }
  if (nf > 0) {
    const lapack_int info = scipy_LAPACKE_dsyevd(LAPACK_ROW_MAJOR, 'V', 'U', nf, H.data(), nf, w.data());
    if (info != 0) throw std::runtime_error("eigendecomposition of the pair graph failed (dsyevd info " +
                                            std::to_string(info) + ")");
  }
  U.assign(H.begin(), H.end());
  mu.resize(nf);
  for (int m = 0; m < nf; ++m) mu[m] = std::max(w[m], 0.5 * shift * *std::min_element(cis.begin(), cis.end()) *
                                                          *std::min_element(cis.begin(), cis.end()));
  scale.assign(cis.begin(), cis.end());

  // D^T D, D the second difference: rows k = 0 .. N_v - 3 hold (1, -2, 1) at k, k + 1, k + 2
  M0.assign(nv, 0.0);
  M1.assign(nv, 0.0);
  M2.assign(nv, 0.0);
  const double row[3] = {1.0, -2.0, 1.0};
  for (int k = 0; k + 2 < nv; ++k)
    for (int a = 0; a < 3; ++a) {
      M0[k + a] += row[a] * row[a];
      if (a + 1 < 3) M1[k + a] += row[a] * row[a + 1];
      if (a + 2 < 3) M2[k + a] += row[a] * row[a + 2];
    }

  mode_start.resize(np + 1);
  for (int r = 0; r <= np; ++r) mode_start[r] = (int) ((long) nf * r / np);
  const int n = blocks.count(), nm = mode_start[blocks.me + 1] - mode_start[blocks.me];
  gf.assign(blocks.size(), 0.0f);
  modes.assign(blocks.size(), 0.0f);
  pencil.assign((size_t) nv * 2 * nm, 0.0);
  scount.resize(np);
  sdispl.resize(np);
  rcount.resize(np);
  rdispl.resize(np);
  int displ = 0;
  for (int r = 0; r < np; ++r) {
    // to rank r: its modes (columns of `modes`) over this block's layers, row by row
    scount[r] = (mode_start[r + 1] - mode_start[r]) * 2 * n;
    sdispl[r] = mode_start[r] * 2 * n;
    // from rank r: this rank's modes over r's layers, row by row
    rcount[r] = nm * 2 * blocks.count(r);
    rdispl[r] = displ;
    displ += rcount[r];
  }
  sendbuf.assign(std::max<size_t>(blocks.size(), (size_t) displ), 0.0f);
  recvbuf.assign(std::max<size_t>(blocks.size(), (size_t) displ), 0.0f);
}

void StraightBundlePreconditioner::set_bending(double B, double l0, double omega)
{
  const int nv = blocks.nlayer, m0 = mode_start[blocks.me], nm = mode_start[blocks.me + 1] - m0;
  const double b = B / (l0 * l0 * l0);
  // the along-filament operator b D^T D + omega D1^T D1: diagonal, first and second superdiagonal
  // (D1^T D1: 1, 2, ..., 2, 1 on the diagonal, -1 beside it)
  std::vector<double> s0(nv), s1(nv), s2(nv);
  for (int i = 0; i < nv; ++i) {
    s0[i] = b * M0[i] + omega * (i == 0 || i == nv - 1 ? 1.0 : 2.0);
    s1[i] = b * M1[i] - (i + 1 < nv ? omega : 0.0);
    s2[i] = b * M2[i];
  }
  d.assign((size_t) nv * nm, 0.0);
  l1.assign((size_t) nv * nm, 0.0);
  l2.assign((size_t) nv * nm, 0.0);
  // banded Cholesky A_m = L L^T of A_m = mu_m I + b D^T D + omega D1^T D1; factor (i, q) of
  // mode q at layer i at i * nm + q (banded_solves)
  std::vector<double> dq(nv), a1(nv), a2(nv);
  for (int q = 0; q < nm; ++q) {
    const double c = mu[m0 + q];
    for (int i = 0; i < nv; ++i) {
      a2[i] = i >= 2 ? s2[i - 2] * dq[i - 2] : 0.0;
      a1[i] = i >= 1 ? (s1[i - 1] - a2[i] * (i >= 2 ? a1[i - 1] : 0.0)) * dq[i - 1] : 0.0;
      const double diag = c + s0[i] - a1[i] * a1[i] - a2[i] * a2[i];
      dq[i] = 1.0 / std::sqrt(diag);
    }
    for (int i = 0; i < nv; ++i) {
      d[(size_t) i * nm + q] = dq[i];
      l1[(size_t) i * nm + q] = a1[i];
      l2[(size_t) i * nm + q] = a2[i];
    }
  }
}

// `modes` (this block's rows (layer, c), a column per mode) -> `pencil` (every layer's rows,
// this rank's modes): on one rank a conversion, on several an all-to-all of column blocks
void StraightBundlePreconditioner::to_pencils()
{
  const int np = blocks.nprocs, nf = blocks.nfil, n2 = 2 * blocks.count();
  const int nm = mode_start[blocks.me + 1] - mode_start[blocks.me];
  if (np == 1) {
    const size_t all = (size_t) n2 * nf;
    for (size_t k = 0; k < all; ++k) pencil[k] = modes[k];
    return;
  }
  for (int r = 0; r < np; ++r) {    // rank r's modes over this block's rows, row by row
    const int m0 = mode_start[r], w = mode_start[r + 1] - m0;
    float *chunk = sendbuf.data() + sdispl[r];
    for (int j = 0; j < n2; ++j)
      std::memcpy(chunk + (size_t) j * w, &modes[(size_t) j * nf + m0], w * sizeof(float));
  }
  MPI_Alltoallv(sendbuf.data(), scount.data(), sdispl.data(), MPI_FLOAT, recvbuf.data(), rcount.data(),
                rdispl.data(), MPI_FLOAT, world);
  for (int r = 0; r < np; ++r) {    // this rank's modes over rank r's rows
    const float *chunk = recvbuf.data() + rdispl[r];
    const size_t first = (size_t) 2 * blocks.start[r] * nm, count = (size_t) rcount[r];
    for (size_t k = 0; k < count; ++k) pencil[first + k] = chunk[k];
  }
}

// the reverse of to_pencils
void StraightBundlePreconditioner::from_pencils()
{
  const int np = blocks.nprocs, nf = blocks.nfil, n2 = 2 * blocks.count();
  const int nm = mode_start[blocks.me + 1] - mode_start[blocks.me];
  if (np == 1) {
    const size_t all = (size_t) n2 * nf;
    for (size_t k = 0; k < all; ++k) modes[k] = (float) pencil[k];
    return;
  }
  for (int r = 0; r < np; ++r) {
    float *chunk = recvbuf.data() + rdispl[r];
    const size_t first = (size_t) 2 * blocks.start[r] * nm, count = (size_t) rcount[r];
    for (size_t k = 0; k < count; ++k) chunk[k] = (float) pencil[first + k];
  }
  MPI_Alltoallv(recvbuf.data(), rcount.data(), rdispl.data(), MPI_FLOAT, sendbuf.data(), scount.data(),
                sdispl.data(), MPI_FLOAT, world);
  for (int r = 0; r < np; ++r) {
    const int m0 = mode_start[r], w = mode_start[r + 1] - m0;
    const float *chunk = sendbuf.data() + sdispl[r];
    for (int j = 0; j < n2; ++j)
      std::memcpy(&modes[(size_t) j * nf + m0], chunk + (size_t) j * w, w * sizeof(float));
  }
}

void StraightBundlePreconditioner::apply(const double *g, double *out)
{
  const int nf = blocks.nfil, nv = blocks.nlayer, n2 = 2 * blocks.count();
  const int nm = mode_start[blocks.me + 1] - mode_start[blocks.me];
  for (int f = 0; f < nf; ++f) {    // C^-1/2
    const float sf = scale[f];
    const double *gr = g + (size_t) f * n2;
    float *row = &gf[(size_t) f * n2];
#pragma omp simd
    for (int j = 0; j < n2; ++j) row[j] = (float) gr[j] * sf;
  }
  if (n2 > 0)    // modes = (U^T g)^T: a row per (layer, c), a column per mode
    scipy_cblas_sgemm(CblasRowMajor, CblasTrans, CblasNoTrans, n2, nf, nf, 1.0f, gf.data(), n2, U.data(), nf,
                      0.0f, modes.data(), nf);
  to_pencils();
  if (nm > 0) banded_solves(pencil.data(), d.data(), l1.data(), l2.data(), nv, nm);    // A_m^-1
  from_pencils();
  if (n2 > 0)    // g = U modes^T
    scipy_cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasTrans, nf, n2, nf, 1.0f, U.data(), nf, modes.data(), nf,
                      0.0f, gf.data(), n2);
  for (int f = 0; f < nf; ++f) {
    const float sf = scale[f];
    const float *row = &gf[(size_t) f * n2];
    double *o = out + (size_t) f * n2;
#pragma omp simd
    for (int j = 0; j < n2; ++j) o[j] = (double) (row[j] * sf);
  }
}

/* ---------------------------------------------------------------------- */

CoarseCorrection::CoarseCorrection(MPI_Comm world_, const LayerBlocks &blocks_, const double *x, int order_) :
    world(world_), blocks(blocks_), order(order_), k(directions(order_))
{
  const int nf = blocks.nfil, nl = blocks.count();
  std::vector<double> cx(nl, 0.0), cy(nl, 0.0);
  for (int f = 0; f < nf; ++f)
    for (int l = 0; l < nl; ++l) {
      cx[l] += x[(size_t) f * 2 * nl + 2 * l] / nf;
      cy[l] += x[(size_t) f * 2 * nl + 2 * l + 1] / nf;
    }
  rel.resize(blocks.size());
  for (int f = 0; f < nf; ++f)
    for (int l = 0; l < nl; ++l) {
      const size_t q = (size_t) f * 2 * nl + 2 * l;
      rel[q] = x[q] - cx[l];
      rel[q + 1] = x[q + 1] - cy[l];
    }
  legendre.assign((size_t) (order + 1) * nl, 0.0);
  const int nv = blocks.nlayer;
  for (int l = 0; l < nl; ++l) {
    const double z = nv > 1 ? 2.0 * (blocks.first() + l) / (nv - 1) - 1.0 : 0.0;
    double prev = 1.0, cur = z;
    legendre[l] = 1.0;
    if (order >= 1) legendre[(size_t) nl + l] = z;
    for (int p = 1; p < order; ++p) {
      const double next = ((2 * p + 1) * z * cur - p * prev) / (p + 1);
      legendre[(size_t) (p + 1) * nl + l] = next;
      prev = cur;
      cur = next;
    }
  }
  gram.assign((size_t) k * k, 0.0);
  std::vector<double> zj(blocks.size());
  for (int j = 0; j < k; ++j) {
    column(j, zj.data());
    const std::vector<double> c = project(zj.data());
    for (int i = 0; i < k; ++i) gram[(size_t) i * k + j] = c[i];
  }
}

void CoarseCorrection::column(int j, double *out) const
{
  std::vector<double> unit(k, 0.0);
  unit[j] = 1.0;
  std::fill(out, out + blocks.size(), 0.0);
  expand(unit, out);
}

// per layer of this block the six field sums of v (6 x layers, field-major)
std::vector<double> CoarseCorrection::field_sums(const double *v) const
{
  const int nf = blocks.nfil, nl = blocks.count();
  std::vector<double> s((size_t) 6 * nl, 0.0);
  for (int f = 0; f < nf; ++f)
    for (int l = 0; l < nl; ++l) {
      const size_t q = (size_t) f * 2 * nl + 2 * l;
      const double rx = rel[q], ry = rel[q + 1], vx = v[q], vy = v[q + 1];
      s[l] += vx;
      s[(size_t) nl + l] += vy;
      s[(size_t) 2 * nl + l] += rx * vx;
      s[(size_t) 3 * nl + l] += ry * vx;
      s[(size_t) 4 * nl + l] += rx * vy;
      s[(size_t) 5 * nl + l] += ry * vy;
    }
  return s;
}

std::vector<double> CoarseCorrection::project(const double *v) const
{
  const int nl = blocks.count();
  const std::vector<double> s = field_sums(v);
  std::vector<double> loc(k, 0.0), all(k, 0.0);
  for (int j = 0; j < k; ++j) {
    const double *p = legendre.data() + (size_t) (j / 6) * nl, *sa = s.data() + (size_t) (j % 6) * nl;
    for (int l = 0; l < nl; ++l) loc[j] += p[l] * sa[l];
  }
  MPI_Allreduce(loc.data(), all.data(), k, MPI_DOUBLE, MPI_SUM, world);
  return all;
}

int CoarseCorrection::set_curvature(const std::vector<double> &zhz, double floor, double range[2])
{
  // an orthonormal basis of span Z: W = V_r Lambda_r^(-1/2) from Z^T Z = V Lambda V^T (the
  // directions with Lambda below 1e-12 of its largest are dependent and dropped)
  std::vector<double> V(gram), lam(k);
  if (scipy_LAPACKE_dsyevd(LAPACK_ROW_MAJOR, 'V', 'U', k, V.data(), k, lam.data()) != 0)
    throw std::runtime_error("eigendecomposition of the coarse directions' Gram matrix failed");
  std::vector<int> kept;
  for (int i = 0; i < k; ++i)
    if (lam[i] > 1e-12 * lam[k - 1]) kept.push_back(i);
  const int r = (int) kept.size();
  std::vector<double> W((size_t) k * r);
  for (int i = 0; i < k; ++i)
    for (int c = 0; c < r; ++c) W[(size_t) i * r + c] = V[(size_t) i * k + kept[c]] / std::sqrt(lam[kept[c]]);
  // H in that basis, W^T (Z^T H Z) W, symmetrised
  std::vector<double> E((size_t) r * r, 0.0), mu(r);
  for (int a = 0; a < r; ++a)
    for (int b = 0; b < r; ++b) {
      double e = 0.0;
      for (int i = 0; i < k; ++i)
        for (int j = 0; j < k; ++j)
          e += W[(size_t) i * r + a] * 0.5 * (zhz[(size_t) i * k + j] + zhz[(size_t) j * k + i]) * W[(size_t) j * r + b];
      E[(size_t) a * r + b] = e;
    }
  if (r > 0 && scipy_LAPACKE_dsyevd(LAPACK_ROW_MAJOR, 'V', 'U', r, E.data(), r, mu.data()) != 0)
    throw std::runtime_error("eigendecomposition of the coarse curvature failed");
  range[0] = r ? mu[0] : 0.0;
  range[1] = r ? mu[r - 1] : 0.0;
  // (Z^T H Z)^-1 in the basis Z: W Y diag(1 / |mu|) Y^T W^T over the |mu| above floor, Y the
  // eigenvectors of E
  std::vector<double> WY((size_t) k * r, 0.0);
  for (int i = 0; i < k; ++i)
    for (int c = 0; c < r; ++c)
      for (int a = 0; a < r; ++a) WY[(size_t) i * r + c] += W[(size_t) i * r + a] * E[(size_t) a * r + c];
  inverse.assign((size_t) k * k, 0.0);
  int used = 0;
  for (int c = 0; c < r; ++c) {
    if (!(std::fabs(mu[c]) > floor)) continue;    // a symmetry of E, or the differences' noise
    ++used;
    const double w = 1.0 / std::fabs(mu[c]);
    for (int i = 0; i < k; ++i)
      for (int j = 0; j < k; ++j) inverse[(size_t) i * k + j] += WY[(size_t) i * r + c] * w * WY[(size_t) j * r + c];
  }
  return used;
}

void CoarseCorrection::add(const double *v, double *out) const
{
  const std::vector<double> zv = project(v);
  std::vector<double> coef(k, 0.0);
  for (int i = 0; i < k; ++i)
    for (int j = 0; j < k; ++j) coef[i] += inverse[(size_t) i * k + j] * zv[j];
  expand(coef, out);
}

// out += Z coef. The fields, as in field_sums: 0, 1 the translation in x, y; 2, 3 x moved by
// rx, ry; 4, 5 y moved by rx, ry (r the position about the layer's centroid)
void CoarseCorrection::expand(const std::vector<double> &coef, double *out) const
{
  const int nf = blocks.nfil, nl = blocks.count();
  // per layer the six fields' amplitudes, sum_p P_p(z_l) coef[a + 6 p]
  std::vector<double> c((size_t) 6 * nl, 0.0);
  for (int j = 0; j < k; ++j) {
    const double *p = legendre.data() + (size_t) (j / 6) * nl;
    double *ca = c.data() + (size_t) (j % 6) * nl;
    for (int l = 0; l < nl; ++l) ca[l] += p[l] * coef[j];
  }
  for (int f = 0; f < nf; ++f)
    for (int l = 0; l < nl; ++l) {
      const size_t q = (size_t) f * 2 * nl + 2 * l;
      const double rx = rel[q], ry = rel[q + 1];
      out[q] += c[l] + c[(size_t) 2 * nl + l] * rx + c[(size_t) 3 * nl + l] * ry;
      out[q + 1] += c[(size_t) nl + l] + c[(size_t) 4 * nl + l] * rx + c[(size_t) 5 * nl + l] * ry;
    }
}
