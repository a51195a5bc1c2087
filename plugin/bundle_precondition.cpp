#include "bundle_precondition.h"

#include <cblas.h>
#include <lapacke.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <string>

using namespace LAMMPS_NS;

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
  pencil.assign((size_t) nm * nv * 2, 0.0);
  scount.resize(np);
  sdispl.resize(np);
  rcount.resize(np);
  rdispl.resize(np);
  int displ = 0;
  for (int r = 0; r < np; ++r) {
    // to rank r: the rows of its modes over this block's layers (contiguous in `modes`)
    scount[r] = (mode_start[r + 1] - mode_start[r]) * 2 * n;
    sdispl[r] = mode_start[r] * 2 * n;
    // from rank r: this rank's modes over r's layers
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
  d.assign((size_t) nm * nv, 0.0);
  l1.assign((size_t) nm * nv, 0.0);
  l2.assign((size_t) nm * nv, 0.0);
  // banded Cholesky A_m = L L^T of A_m = mu_m I + b D^T D + omega D1^T D1
  for (int q = 0; q < nm; ++q) {
    const double c = mu[m0 + q];
    double *dq = &d[(size_t) q * nv], *a1 = &l1[(size_t) q * nv], *a2 = &l2[(size_t) q * nv];
    for (int i = 0; i < nv; ++i) {
      a2[i] = i >= 2 ? s2[i - 2] * dq[i - 2] : 0.0;
      a1[i] = i >= 1 ? (s1[i - 1] - a2[i] * (i >= 2 ? a1[i - 1] : 0.0)) * dq[i - 1] : 0.0;
      const double diag = c + s0[i] - a1[i] * a1[i] - a2[i] * a2[i];
      dq[i] = 1.0 / std::sqrt(diag);
    }
  }
}

void StraightBundlePreconditioner::to_pencils()
{
  const int nv = blocks.nlayer, np = blocks.nprocs, nm = mode_start[blocks.me + 1] - mode_start[blocks.me];
  const float *in = modes.data();
  if (np > 1) {
    MPI_Alltoallv(modes.data(), scount.data(), sdispl.data(), MPI_FLOAT, recvbuf.data(), rcount.data(),
                  rdispl.data(), MPI_FLOAT, world);
    in = recvbuf.data();
  }
  for (int r = 0; r < np; ++r) {
    const int nr = blocks.count(r), l0 = blocks.start[r];
    const float *chunk = in + (np > 1 ? rdispl[r] : 0);
    for (int q = 0; q < nm; ++q)
      for (int j = 0; j < 2 * nr; ++j) pencil[((size_t) q * nv + l0) * 2 + j] = chunk[(size_t) q * 2 * nr + j];
  }
}

void StraightBundlePreconditioner::from_pencils()
{
  const int nv = blocks.nlayer, np = blocks.nprocs, nm = mode_start[blocks.me + 1] - mode_start[blocks.me];
  float *out = np > 1 ? sendbuf.data() : modes.data();
  for (int r = 0; r < np; ++r) {
    const int nr = blocks.count(r), l0 = blocks.start[r];
    float *chunk = out + (np > 1 ? rdispl[r] : 0);
    for (int q = 0; q < nm; ++q)
      for (int j = 0; j < 2 * nr; ++j) chunk[(size_t) q * 2 * nr + j] = (float) pencil[((size_t) q * nv + l0) * 2 + j];
  }
  if (np > 1)
    MPI_Alltoallv(sendbuf.data(), rcount.data(), rdispl.data(), MPI_FLOAT, modes.data(), scount.data(),
                  sdispl.data(), MPI_FLOAT, world);
}

void StraightBundlePreconditioner::apply(const double *g, double *out)
{
  const int nf = blocks.nfil, nv = blocks.nlayer, n2 = 2 * blocks.count();
  const int nm = mode_start[blocks.me + 1] - mode_start[blocks.me];
  for (int f = 0; f < nf; ++f)    // C^-1/2
    for (int j = 0; j < n2; ++j) gf[(size_t) f * n2 + j] = (float) g[(size_t) f * n2 + j] * scale[f];
  if (n2 > 0)    // modes = U^T g
    scipy_cblas_sgemm(CblasRowMajor, CblasTrans, CblasNoTrans, nf, n2, nf, 1.0f, U.data(), nf, gf.data(), n2,
                      0.0f, modes.data(), n2);
  to_pencils();
  for (int q = 0; q < nm; ++q) {    // A_m^-1 along the filament, x and y together
    const double *dq = &d[(size_t) q * nv], *a1 = &l1[(size_t) q * nv], *a2 = &l2[(size_t) q * nv];
    double *p = &pencil[(size_t) q * nv * 2];
    for (int i = 0; i < nv; ++i)
      for (int c = 0; c < 2; ++c) {
        double v = p[2 * i + c];
        if (i >= 1) v -= a1[i] * p[2 * (i - 1) + c];
        if (i >= 2) v -= a2[i] * p[2 * (i - 2) + c];
        p[2 * i + c] = v * dq[i];
      }
    for (int i = nv - 1; i >= 0; --i)
      for (int c = 0; c < 2; ++c) {
        double v = p[2 * i + c];
        if (i + 1 < nv) v -= a1[i + 1] * p[2 * (i + 1) + c];
        if (i + 2 < nv) v -= a2[i + 2] * p[2 * (i + 2) + c];
        p[2 * i + c] = v * dq[i];
      }
  }
  from_pencils();
  if (n2 > 0)    // g = U modes
    scipy_cblas_sgemm(CblasRowMajor, CblasNoTrans, CblasNoTrans, nf, n2, nf, 1.0f, U.data(), nf, modes.data(), n2,
                      0.0f, gf.data(), n2);
  for (int f = 0; f < nf; ++f)
    for (int j = 0; j < n2; ++j) out[(size_t) f * n2 + j] = (double) (gf[(size_t) f * n2 + j] * scale[f]);
}
