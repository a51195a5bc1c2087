#include "fix_bundle_contact.h"

#include "atom.h"
#include "comm.h"
#include "error.h"
#include "neighbor.h"
#include "simd_clones.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <initializer_list>
#include <fstream>
#include <sstream>
#include <string>

using namespace LAMMPS_NS;
using namespace FixConst;

namespace {

// positions of `count` consecutive atoms (rows of 3 in x) into the vertex tables
LMPBUNDLE_SIMD_CLONES
void copy_positions(const double *x, int count, double *X, double *Y)
{
#pragma GCC ivdep
  for (int k = 0; k < count; ++k) {
    X[k] = x[3 * k];
    Y[k] = x[3 * k + 1];
  }
}

// cohesion forces added to `count` consecutive atoms (rows of 3 in f), their z forces zeroed
// if ZeroZ (the fixed layers)
template <bool ZeroZ>
LMPBUNDLE_SIMD_CLONES
void add_forces(double *f, int count, const double *FX, const double *FY)
{
#pragma GCC ivdep
  for (int k = 0; k < count; ++k) {
    f[3 * k] += FX[k];
    f[3 * k + 1] += FY[k];
    if (ZeroZ) f[3 * k + 2] = 0.0;
  }
}

// Segments m in [m0, m1) of one filament (tables from its layer 0): the in-plane vector to
// the next vertex and 1/|segment|^2 in 3D (NaN where a vertex is absent); the cohesion forces
// of vertices [m0, m1] zeroed (m1 is the last present vertex or the first absent one). Returns
// the largest squared in-plane length of the segments that start at an owned vertex, NaN if one
// of them has an absent end (`poison`: the maximum may drop a NaN, the sum keeps it).
LMPBUNDLE_SIMD_CLONES
double segments(const double *X, const double *Y, const double *own, int m0, int m1, double l02, double *EX,
                double *EY, double *EINV, double *FX, double *FY)
{
  double largest = 0.0, poison = 0.0;
#pragma omp simd reduction(max : largest) reduction(+ : poison)
  for (int m = m0; m < m1; ++m) {
    const double dx = X[m + 1] - X[m], dy = Y[m + 1] - Y[m];
    EX[m] = dx;
    EY[m] = dy;
    EINV[m] = 1.0 / (dx * dx + dy * dy + l02);
    FX[m] = FY[m] = 0.0;
    const double r2 = own[m] != 0.0 ? dx * dx + dy * dy : 0.0;
    largest = largest > r2 ? largest : r2;
    poison += 0.0 * r2;
  }
  FX[m1] = FY[m1] = 0.0;
  return largest + poison;
}

// Per vertex n in [n0, n1) of one filament (nseg segments): the largest squared in-plane run of
// its segments [n - h, n + h - 1] clipped to the filament, infinity if one of them is not among
// the present segments [m0, m1) (or has an absent end: its run is NaN). A sliding maximum over
// windows of 2h segments in three passes (van Herk / Gil-Werman: maxima within blocks of 2h
// from the left and from the right); `scratch` holds the runs and the two passes.
void local_runs(const double *EX, const double *EY, int nseg, int m0, int m1, int n0, int n1, int h,
                std::vector<double> &scratch, double *out)
{
  const int w = 2 * h, first = n0 - h, len = n1 - n0 + w - 1;
  scratch.resize(3 * (size_t) len);
  double *v = scratch.data(), *left = v + len, *right = left + len;
  for (int k = 0; k < len; ++k) {
    const int m = first + k;
    double r = 0.0;    // beyond the filament's ends: no segment
    if (m >= 0 && m < nseg) {
      r = m >= m0 && m < m1 ? EX[m] * EX[m] + EY[m] * EY[m] : INFINITY;
      r = std::isnan(r) ? INFINITY : r;
    }
    v[k] = r;
  }
  for (int k = 0; k < len; ++k) left[k] = k % w == 0 ? v[k] : std::max(left[k - 1], v[k]);
  for (int k = len - 1; k >= 0; --k) right[k] = k % w == w - 1 || k == len - 1 ? v[k] : std::max(right[k + 1], v[k]);
  for (int n = n0; n < n1; ++n) out[n] = std::max(right[n - n0], left[n - n0 + w - 1]);
}

}    // namespace

FixBundleContact::FixBundleContact(LAMMPS *lmp, int narg, char **arg) :
    Fix(lmp, narg, arg), eps(1.0), delta0(1.0), l0(-1.0), zero_fz(false), nfil(0), nlayer(0), evaluations(0), built_at(-1), built_nlocal(-1),
    energy_local(0.0), energy_all(0.0), energy_valid(false)
{
  if (narg < 4) error->all(FLERR, "Illegal fix bundle/contact command: need a topology file");
  int iarg = 4;
  while (iarg < narg) {
    if (iarg + 1 >= narg) error->all(FLERR, "fix bundle/contact: keyword {} needs a value", arg[iarg]);
    if (strcmp(arg[iarg], "eps") == 0)
      eps = utils::numeric(FLERR, arg[iarg + 1], false, lmp);
    else if (strcmp(arg[iarg], "delta0") == 0)
      delta0 = utils::numeric(FLERR, arg[iarg + 1], false, lmp);
    else if (strcmp(arg[iarg], "l0") == 0)
      l0 = utils::numeric(FLERR, arg[iarg + 1], false, lmp);
    else if (strcmp(arg[iarg], "zero_fz") == 0)
      zero_fz = utils::logical(FLERR, arg[iarg + 1], false, lmp) != 0;
    else
      error->all(FLERR, "fix bundle/contact: unknown keyword {}", arg[iarg]);
    iarg += 2;
  }
  if (eps < 0.0) error->all(FLERR, "fix bundle/contact: eps = {} must be >= 0", eps);
  if (delta0 <= 0.0) error->all(FLERR, "fix bundle/contact: delta0 = {} must be > 0", delta0);
  if (!atom->molecular) error->all(FLERR, "fix bundle/contact needs a molecular atom style");

  read_topology(arg[3]);

  scalar_flag = 1;
  vector_flag = 1;
  size_vector = 4;
  global_freq = 1;
  extscalar = 1;
  extvector = 0;
  energy_global_flag = 1;
  // the global virial of the cohesion forces (compute pressure), on by default as for the other
  // parts of the force field; per-atom virials are not tallied (compute stress/atom omits the fix)
  virial_global_flag = 1;
  thermo_virial = 1;
  comm_reverse = 2;
  dynamic_group_allow = 0;
  tau_local.assign(nfil, 0.0);
  tau.assign(nfil, 0.0);
  tau_hyp.assign(nfil, 1.0);
  const size_t nv = (size_t) nfil * nlayer;
  for (auto *table : {&X, &Y, &EX, &EY, &EINV, &TL, &SL, &R2}) table->assign(nv, NAN);
  for (auto *table : {&OWN, &FX, &FY}) table->assign(nv, 0.0);
  for (auto *table : {&gx, &gy, &so, &st, &flagged, &en}) table->assign(nlayer + 2 * kScratchPad, 0.0);
  for (auto *range : {&lo, &hi, &plo, &phi}) range->assign(nfil, 0);
  nchunk = (nlayer + kWindowChunk - 1) / kWindowChunk;
  centre.assign(nbr_list.size() * nchunk, 0);
  halfwidth.assign(nbr_list.size() * nchunk, 1);
  for (int k = 0; k < 3; ++k) stats_local[k] = stats_all[k] = 0.0;
}

FixBundleContact::~FixBundleContact() = default;

void FixBundleContact::read_topology(const char *path)
{
  // rank 0 reads, everyone receives: N_f, N_v and the 1-based pairs i < j
  std::vector<int> flat;
  int header[3] = {0, 0, 0};    // nfil, nlayer, status
  std::string msg;
  if (comm->me == 0) {
    std::ifstream in(path);
    if (!in) {
      msg = fmt::format("fix bundle/contact: cannot open topology file {}", path);
      header[2] = 1;
    } else {
      std::string line;
      bool have_header = false;
      long lineno = 0;
      while (std::getline(in, line)) {
        ++lineno;
        auto first = line.find_first_not_of(" \t\r");
        if (first == std::string::npos || line[first] == '#') continue;
        std::istringstream ss(line);
        long a, b;
        std::string extra;
        if (!(ss >> a >> b) || (ss >> extra)) {
          msg = fmt::format("fix bundle/contact: topology file {} line {} is garbled: '{}' "
                            "(expected two integers)", path, lineno, line);
          header[2] = 1;
          break;
        }
        if (!have_header) {
          header[0] = (int) a;
          header[1] = (int) b;
          have_header = true;
          continue;
        }
        if (a < 1 || b < 1 || a > header[0] || b > header[0] || a >= b) {
          msg = fmt::format("fix bundle/contact: topology file {} line {}: pair {} {} is "
                            "invalid (allowed 1 <= i < j <= N_f = {})", path, lineno, a, b, header[0]);
          header[2] = 1;
          break;
        }
        flat.push_back((int) a - 1);
        flat.push_back((int) b - 1);
      }
      if (!header[2] && !have_header) {
        msg = fmt::format("fix bundle/contact: topology file {} has no 'N_f N_v' line", path);
        header[2] = 1;
      }
    }
  }
  MPI_Bcast(header, 3, MPI_INT, 0, world);
  if (header[2]) error->one(FLERR, msg.empty() ? std::string("fix bundle/contact: bad topology") : msg);
  nfil = header[0];
  nlayer = header[1];
  if (nfil < 1 || nlayer < 3)
    error->all(FLERR, "fix bundle/contact: topology has N_f = {}, N_v = {} (allowed N_f >= 1, N_v >= 3)",
               nfil, nlayer);
  if (atom->natoms != (bigint) nfil * nlayer)
    error->all(FLERR, "fix bundle/contact: the system has {} atoms but the topology file {} says "
               "N_f * N_v = {} * {} = {}", atom->natoms, path, nfil, nlayer, (bigint) nfil * nlayer);
  int npairs = (int) flat.size() / 2;
  MPI_Bcast(&npairs, 1, MPI_INT, 0, world);
  flat.resize(2 * npairs);
  MPI_Bcast(flat.data(), 2 * npairs, MPI_INT, 0, world);

  std::vector<int> count(nfil, 0);
  for (int p = 0; p < npairs; ++p) {
    count[flat[2 * p]]++;
    count[flat[2 * p + 1]]++;
  }
  nbr_start.assign(nfil + 1, 0);
  for (int i = 0; i < nfil; ++i) nbr_start[i + 1] = nbr_start[i] + count[i];
  nbr_list.assign(nbr_start[nfil], 0);
  std::vector<int> fill(nbr_start.begin(), nbr_start.end() - 1);
  for (int p = 0; p < npairs; ++p) {
    int a = flat[2 * p], b = flat[2 * p + 1];
    nbr_list[fill[a]++] = b;
    nbr_list[fill[b]++] = a;
  }
}

int FixBundleContact::setmask()
{
  return POST_FORCE | MIN_POST_FORCE;
}

void FixBundleContact::init()
{
  if (atom->map_style == Atom::MAP_NONE)
    error->all(FLERR, "fix bundle/contact needs an atom map (atom_modify map array)");
  if (atom->tag_enable == 0) error->all(FLERR, "fix bundle/contact needs atom IDs");
  if (l0 <= 0.0) {
    // layer spacing from atoms 1 and 2 (vertices 0 and 1 of filament 1)
    double zl[2] = {0.0, 0.0}, zg[2];
    int m0 = atom->map(1), m1 = atom->map(2);
    if (m0 >= 0 && m0 < atom->nlocal) zl[0] = atom->x[m0][2];
    if (m1 >= 0 && m1 < atom->nlocal) zl[1] = atom->x[m1][2];
    MPI_Allreduce(zl, zg, 2, MPI_DOUBLE, MPI_SUM, world);
    l0 = zg[1] - zg[0];
    if (l0 <= 0.0) error->all(FLERR, "fix bundle/contact: layer spacing from atoms 1, 2 is {} (must be > 0)", l0);
  }
}

void FixBundleContact::setup(int vflag)
{
  reset_windows();
  post_force(vflag);
}

void FixBundleContact::min_setup(int vflag)
{
  reset_windows();
  post_force(vflag);
}

// Every run and minimisation starts from the same window state, so that its numbers depend on
// its starting positions only (the windows change which contacts the stream certifies, hence
// the order of the force sums in the last bits): a resumed sweep repeats an uninterrupted one.
void FixBundleContact::reset_windows()
{
  std::fill(centre.begin(), centre.end(), (signed char) 0);
  std::fill(halfwidth.begin(), halfwidth.end(), (signed char) 1);
  evaluations = 0;
}

void FixBundleContact::min_post_force(int vflag)
{
  post_force(vflag);
}

void FixBundleContact::post_force(int vflag)
{
  v_init(vflag);
  compute_contacts();
  double *f = atom->f[0];
  for (const Run &r : runs)
    if (r.atom < atom->nlocal) {
      if (zero_fz)
        add_forces<true>(f + 3 * r.atom, r.count, &FX[r.vertex], &FY[r.vertex]);
      else
        add_forces<false>(f + 3 * r.atom, r.count, &FX[r.vertex], &FY[r.vertex]);
    }
}

void FixBundleContact::missing(int filament, int layer, tagint needed_by)
{
  error->one(FLERR, "fix bundle/contact: vertex {} of filament {} (atom {}), needed by atom {}, "
             "is not on rank {}; increase comm_modify cutoff",
             layer, filament + 1, (tagint) filament * nlayer + layer + 1, needed_by, comm->me);
}

namespace {

// One ordered pair i -> j over layers [n0, n1): the distance from vertex (i, n) to the 2K
// segments q - K .. q + K - 1 of j around vertex q = n + c (c, K: the window centre and
// half-width of the pair's chunk), certified as in window_contact, with j's local tau at layer
// n, at the edge vertices q + K (height zu above the vertex) and q - K (zd below). Branch-free,
// so that the compiler vectorises it; per-lane results go to scratch rows. Certified owned
// contacts add their energy and their force on (i, n); the force on j's closest segment
// (offset `so` from q, parameter `st`, force g) is added after the loop. Owned contacts that the window does not certify (or that touch a missing vertex) are
// marked in `flagged` and left to window_contact. Returns the energy; `offset` sums the closest
// point's height above layer n (in layer spacings) over the certified contacts, `nflag` counts
// the flagged contacts and `nowned` the owned ones.
struct Stream {
  const double *xi, *yi, *own;                      // vertex (i, n)
  const double *xj, *yj, *ex, *ey, *einv;           // filament j
  const double *tl, *sl, *r2;                       // j's local tau, (1 + tau^2)^(1/2), reach^2 at layer n
  double *fxi, *fyi, *fxj, *fyj;
  double *gx, *gy, *so, *st, *flagged, *en;         // scratch rows, one entry per layer
};

template <int K>
// compiled for AVX-512, AVX2 and the baseline, chosen at load time (same results: no FMA contraction)
LMPBUNDLE_SIMD_CLONES
double contact_stream(const Stream &sm, int n0, int n1, int c, double l0, double eps, double delta0, double &offset,
                      int &nflag, int &nowned)
{
  const double *__restrict xi = sm.xi, *__restrict yi = sm.yi, *__restrict own = sm.own;
  const double *__restrict tl = sm.tl, *__restrict sl = sm.sl, *__restrict r2 = sm.r2;
  const double *__restrict xj = sm.xj + c, *__restrict yj = sm.yj + c;
  const double *__restrict ex = sm.ex + c, *__restrict ey = sm.ey + c, *__restrict einv = sm.einv + c;
  double *__restrict fxi = sm.fxi, *__restrict fyi = sm.fyi;
  double *__restrict gxs = sm.gx, *__restrict gys = sm.gy, *__restrict sos = sm.so, *__restrict sts = sm.st;
  double *__restrict fl = sm.flagged, *__restrict en = sm.en;
  const double zu = (K + c) * l0, zd = (K - c) * l0;       // heights of q + K above, q - K below
#pragma GCC ivdep
  for (int n = n0; n < n1; ++n) {
    double best = INFINITY, bt = 0.0, bo = 0.0, bx = 0.0, by = 0.0, poison = 0.0;
    // segment q + o from its start vertex, with the arithmetic of window_contact and of the
    // reference; ascending o, so that ties break towards the lower segment as there
    for (int o = -K; o < K; ++o) {
      const double rx = xi[n] - xj[n + o], ry = yi[n] - yj[n + o], rz = (-c - o) * l0;
      const double ux = ex[n + o], uy = ey[n + o];
      double t = (rx * ux + ry * uy + rz * l0) * einv[n + o];
      t = t > 0.0 ? t : 0.0;    // (written as max and min: a NaN t becomes 0, its d2 stays NaN)
      t = t < 1.0 ? t : 1.0;
      const double dx = rx - t * ux, dy = ry - t * uy, dz = rz - t * l0;
      const double d2 = dx * dx + dy * dy + dz * dz;
      poison += 0.0 * d2;    // NaN if a vertex of this segment is missing on the rank
      const bool closer = d2 < best;
      best = closer ? d2 : best;
      bt = closer ? t : bt;
      bo = closer ? (double) o : bo;
      bx = closer ? dx : bx;
      by = closer ? dy : by;
    }
    best += poison;    // a missing vertex anywhere in the window leaves the contact uncertified
    const double dist = sqrt(best);
    // certificates at the edge vertices q + K and q - K
    const double px = xi[n] - xj[n + K], py = yi[n] - yj[n + K], r2u = px * px + py * py;
    const double mx = xi[n] - xj[n - K], my = yi[n] - yj[n - K], r2d = mx * mx + my * my;
    const double tj = tl[n], reach_u = dist * sl[n] - tj * zu, reach_d = dist * sl[n] - tj * zd;
    // (bitwise logic, no short-circuit control flow, so that the loop vectorises)
    const bool nu = tj * tj * r2u <= zu * zu, nd = tj * tj * r2d <= zd * zd;
    const bool cu = (nu & (r2u + zu * zu >= best)) | ((!nu) & ((reach_u <= 0.0) | (r2u >= reach_u * reach_u)));
    const bool cd = (nd & (r2d + zd * zd >= best)) | ((!nd) & ((reach_d <= 0.0) | (r2d >= reach_d * reach_d)));
    const bool owned = own[n] != 0.0;
    const bool take = owned & cu & cd & (best <= r2[n]);
    fl[n] = own[n] - (take ? 1.0 : 0.0);    // 1 for owned contacts left to window_contact
    const double stretch = dist - delta0;
    en[n] = take ? 0.25 * eps * stretch * stretch : 0.0;
    const double coef = 0.5 * eps * stretch / dist;    // dE/dDelta / Delta
    const double gx = take ? coef * bx : 0.0, gy = take ? coef * by : 0.0;
    fxi[n] -= gx;
    fyi[n] -= gy;
    gxs[n] = gx;
    gys[n] = gy;
    sos[n] = take ? bo : 0.0;
    sts[n] = take ? bt : 0.0;
  }
  // the closest segment's ends, pulled rather than pushed so that this loop vectorises too:
  // vertex q + m of j takes (1 - t) g from the contacts n = m - o whose closest segment is
  // q + o, and t g from n = m - o - 1; those n reach 2K layers beyond [n0, n1) on each side,
  // where the scratch rows are zeroed here (so the edges need no test)
  for (int k = 1; k <= 2 * K; ++k) {
    gxs[n0 - k] = gys[n0 - k] = sos[n0 - k] = sts[n0 - k] = 0.0;
    gxs[n1 + k - 1] = gys[n1 + k - 1] = sos[n1 + k - 1] = sts[n1 + k - 1] = 0.0;
  }
  double *__restrict fxj = sm.fxj + c, *__restrict fyj = sm.fyj + c;
#pragma GCC ivdep
  for (int m = n0 - K; m < n1 + K; ++m) {
    double sx = 0.0, sy = 0.0;
    for (int o = -K; o < K; ++o) {
      const double wa = sos[m - o] == o ? 1.0 - sts[m - o] : 0.0;
      const double wb = sos[m - o - 1] == o ? sts[m - o - 1] : 0.0;
      sx += wa * gxs[m - o] + wb * gxs[m - o - 1];
      sy += wa * gys[m - o] + wb * gys[m - o - 1];
    }
    fxj[m] += sx;
    fyj[m] += sy;
  }
  // the sums, in SIMD lanes (a plain floating-point sum does not vectorise)
  double esum = 0.0, osum = 0.0, fsum = 0.0, nsum = 0.0;
#pragma omp simd reduction(+ : esum, osum, fsum, nsum)
  for (int n = n0; n < n1; ++n) {
    esum += en[n];
    osum += (own[n] - fl[n]) * (c + sos[n] + sts[n]);
    fsum += fl[n];
    nsum += own[n];
  }
  offset = osum;
  nflag = (int) fsum;
  nowned = (int) nsum;
  return esum;
}

}    // namespace

void FixBundleContact::gather()
{
  const int nlocal = atom->nlocal;
  const int nall = nlocal + atom->nghost;
  const double l02 = l0 * l0;

  // which vertex each local and ghost atom is, which layers of each filament are owned (lo, hi)
  // and present (plo, phi), and the runs of atoms with consecutive IDs: only after LAMMPS
  // rebuilt its lists (atoms migrate, ghosts change, atoms are sorted only then); entries of
  // vertices absent on this rank are NaN, not owned
  if (neighbor->ncalls != built_at || nall != (int) touched.size() || nlocal != built_nlocal) {
    for (tagint t : touched) {
      X[t] = Y[t] = EX[t] = EY[t] = EINV[t] = TL[t] = SL[t] = R2[t] = NAN;
      OWN[t] = 0.0;
    }
    touched.resize(nall);
    runs.clear();
    std::fill(lo.begin(), lo.end(), nlayer);
    std::fill(hi.begin(), hi.end(), 0);
    std::fill(plo.begin(), plo.end(), nlayer);
    std::fill(phi.begin(), phi.end(), 0);
    for (int a = 0; a < nall; ++a) {
      const tagint t = atom->tag[a] - 1;
      touched[a] = t;
      // a run never spans local and ghost atoms (forces are added to the local ones only)
      if (a == 0 || a == nlocal || t != touched[a - 1] + 1)
        runs.push_back({a, t, 0});
      runs.back().count++;
      const int i = (int) (t / nlayer), n = (int) (t % nlayer);
      plo[i] = std::min(plo[i], n);
      phi[i] = std::max(phi[i], n + 1);
      if (a < nlocal) {
        OWN[t] = 1.0;
        lo[i] = std::min(lo[i], n);
        hi[i] = std::max(hi[i], n + 1);
      }
    }
    built_at = neighbor->ncalls;
    built_nlocal = nlocal;
  }
  const double *x = atom->x[0];
  for (const Run &r : runs) copy_positions(x + 3 * r.atom, r.count, &X[r.vertex], &Y[r.vertex]);
  // per filament over its present layers: forces zeroed, segments; tau_j, the largest in-plane
  // run per unit height of its owned segments (over all ranks below)
  for (int i = 0; i < nfil; ++i) {
    tau_local[i] = 0.0;
    if (plo[i] >= phi[i]) continue;
    const size_t base = (size_t) i * nlayer;
    // a rank's present layers of one filament are a short stretch of its table rows, which the
    // hardware prefetcher only finds after a few misses: start the next filament's rows early
    if (i + 1 < nfil && plo[i + 1] < phi[i + 1]) {
      const size_t next = base + nlayer + plo[i + 1];
      for (int line = 0; line < 4; ++line)
        for (const double *row : {&X[next], &Y[next], &OWN[next], &EX[next], &EY[next], &EINV[next], &FX[next], &FY[next]})
          __builtin_prefetch(row + 8 * line);
    }
    const double run2 = segments(&X[base], &Y[base], &OWN[base], plo[i], std::min(phi[i], nlayer - 1), l02,
                                 &EX[base], &EY[base], &EINV[base], &FX[base], &FY[base]);
    if (std::isnan(run2))
      for (int m = lo[i]; m < std::min(hi[i], nlayer - 1); ++m)
        if (OWN[base + m] != 0.0 && std::isnan(EINV[base + m])) missing(i, m + 1, base + m + 1);
    tau_local[i] = sqrt(run2) / l0;
    local_runs(&EX[base], &EY[base], nlayer - 1, plo[i], std::min(phi[i], nlayer) - 1, plo[i], phi[i],
               reach_layers(), runs_scratch, &R2[base]);
  }
  MPI_Allreduce(tau_local.data(), tau.data(), nfil, MPI_DOUBLE, MPI_MAX, world);
  for (int j = 0; j < nfil; ++j) tau_hyp[j] = sqrt(1.0 + tau[j] * tau[j]);
  // the local tau of each present vertex (the certificates of compute_contacts), bounded by
  // tau_j; where a segment within the reach is not on this rank, tau_j and an unbounded reach.
  // R2 holds local_runs' sliding maxima until here, then the squared reach
  const double reach = reach_layers() * l0, reach2 = reach * reach;
  for (int j = 0; j < nfil; ++j) {
    const size_t base = (size_t) j * nlayer;
    for (int n = plo[j]; n < phi[j]; ++n) {
      const double run2 = R2[base + n];
      const bool local = run2 < INFINITY;
      const double t = local ? std::min(sqrt(run2) / l0, tau[j]) : tau[j];
      TL[base + n] = t;
      SL[base + n] = sqrt(1.0 + t * t);
      R2[base + n] = local ? reach2 : INFINITY;
    }
  }
}

// The closest point of filament j to vertex (i, n) by the general window search; adds the
// energy and forces, returns the closest point's height above layer n in layer spacings.
double FixBundleContact::window_contact(int i, int n, int j, double &e, double &tested, double &widened)
{
  const tagint ta = (tagint) i * nlayer + n, base = (tagint) j * nlayer;
  const double xa = X[ta], ya = Y[ta];
  const double tj = tau[j], sj = tau_hyp[j];
  // the local tau of j at layer n (see gather), used while the closest point found is within
  // the reach
  const double tl = TL[base + n], sl = SL[base + n], reach2 = R2[base + n];
  double best = INFINITY, dist = INFINITY, bt = 0.0, bdx = 0.0, bdy = 0.0;
  tagint bs = -1;
  // segments m in [n-k, n+k-1]: start with k = 1 and widen each side until it is certified.
  // Side certificate (above; below is the mirror image): every point of filament j beyond
  // the window edge vertex e = n+k, at height zeta + u (zeta = k l0, u >= 0), lies within
  // tau_j u of X_j(e) in the plane, so its squared distance is at least
  // min_u (rho_e - tau_j u)^2 + (zeta + u)^2 = rho_e^2 + zeta^2 (u* <= 0) or
  // (rho_e + tau_j zeta)^2 / (1 + tau_j^2), with rho_e = |P - X_j(e)|. Compared without a
  // square root of rho_e: the second case is rho_e >= |best|^(1/2) (1 + tau_j^2)^(1/2) - tau_j zeta.
  bool up = false, down = false;
  for (int k = 1; !(up && down); ++k) {
    for (int side = 0; side < 2; ++side) {
      if (side ? up : down) continue;
      const int m = side ? n + k - 1 : n - k;
      if (m < 0 || m > nlayer - 2) {
        (side ? up : down) = true;    // no segment left on this side
        continue;
      }
      const tagint sgm = base + m;
      if (std::isnan(EINV[sgm])) missing(j, std::isnan(X[sgm]) ? m : m + 1, ta + 1);
      const double rx = xa - X[sgm], ry = ya - Y[sgm], rz = (n - m) * l0;
      double t = (rx * EX[sgm] + ry * EY[sgm] + rz * l0) * EINV[sgm];
      t = t < 0.0 ? 0.0 : (t > 1.0 ? 1.0 : t);
      const double dx = rx - t * EX[sgm], dy = ry - t * EY[sgm], dz = rz - t * l0;
      const double d2 = dx * dx + dy * dy + dz * dz;
      tested += 1.0;
      if (d2 < best) {
        best = d2;
        bt = t;
        bdx = dx;
        bdy = dy;
        bs = sgm;
      }
    }
    const double zeta = k * l0;
    dist = sqrt(best);
    const bool near = best <= reach2;
    const double t = near ? tl : tj, reach = dist * (near ? sl : sj) - t * zeta;
    for (int side = 0; side < 2; ++side) {
      if (side ? up : down) continue;
      const tagint edge = base + (side ? n + k : n - k);
      const double ex_ = xa - X[edge], ey_ = ya - Y[edge];
      const double r2 = ex_ * ex_ + ey_ * ey_;
      const bool certified = t * t * r2 <= zeta * zeta ? r2 + zeta * zeta >= best
                                                       : (reach <= 0.0 || r2 >= reach * reach);
      if (certified) (side ? up : down) = true;
    }
    if (k == 2 && !(up && down)) widened += 1.0;
  }
  const double stretch = dist - delta0;
  e += 0.25 * eps * stretch * stretch;
  const double coef = 0.5 * eps * stretch / dist;    // dE/dDelta / Delta
  const double gx = coef * bdx, gy = coef * bdy;
  FX[ta] -= gx;
  FY[ta] -= gy;
  FX[bs] += (1.0 - bt) * gx;
  FY[bs] += (1.0 - bt) * gy;
  FX[bs + 1] += bt * gx;
  FY[bs + 1] += bt * gy;
  return (double) (bs - base - n) + bt;
}

void FixBundleContact::compute_contacts()
{
  gather();

  // every ordered neighbour pair (i, j), in chunks of kWindowChunk layers: the owned layers of i
  // in the chunk in one vectorised stream with a window of half-width K centred c layers away,
  // both the chunk's from the last evaluation (K grows when more than 1/16 of the chunk's
  // contacts were left uncertified, and is probed one smaller every 64 evaluations), so that a
  // bend or kink widens the windows where it is, not along the whole filament; the rest by
  // window_contact
  double e = 0.0, tested = 0.0, widened = 0.0, searched = 0.0;
  const bool probe = (++evaluations % 64) == 0;
  for (int i = 0; i < nfil; ++i) {
    if (lo[i] >= hi[i]) continue;
    const size_t bi = (size_t) i * nlayer;
    for (int q = nbr_start[i]; q < nbr_start[i + 1]; ++q) {
      const int j = nbr_list[q];
      const size_t bj = (size_t) j * nlayer;
      const Stream sm{&X[bi], &Y[bi], &OWN[bi], &X[bj], &Y[bj], &EX[bj], &EY[bj], &EINV[bj], &TL[bj], &SL[bj],
                      &R2[bj], &FX[bi], &FY[bi], &FX[bj], &FY[bj], &gx[kScratchPad], &gy[kScratchPad],
                      &so[kScratchPad], &st[kScratchPad], &flagged[kScratchPad], &en[kScratchPad]};
      for (int g = lo[i] / kWindowChunk; g * kWindowChunk < hi[i]; ++g) {
        const size_t w = (size_t) q * nchunk + g;
        const int a = std::max(lo[i], g * kWindowChunk), b = std::min(hi[i], (g + 1) * kWindowChunk);
        const int K = probe && halfwidth[w] > 1 ? halfwidth[w] - 1 : halfwidth[w];
        const int cmax = K - 1;    // |c| < K: the edge vertices strictly above and below the vertex
        const int c = std::max(-cmax, std::min(cmax, (int) centre[w]));
        const int n0 = std::max(a, K - c), n1 = std::min(b, nlayer - K - c);
        double offset = 0.0, rest = 0.0;
        int nflag = 0, counted = 0, owned = 0;
        // the general search for the owned layers of [from, to) that need it
        auto search = [&](int from, int to, bool flagged_only = false) {
          for (int n = from; n < to; ++n) {
            if (OWN[bi + n] == 0.0 || (flagged_only && flagged[kScratchPad + n] == 0.0)) continue;
            rest += window_contact(i, n, j, e, tested, widened);
            ++counted;
            searched += 1.0;
          }
        };
        if (n0 < n1) {
          // each contact certified with the local tau of j at its layer (see gather)
          if (K == 1)
            e += contact_stream<1>(sm, n0, n1, c, l0, eps, delta0, offset, nflag, owned);
          else if (K == 2)
            e += contact_stream<2>(sm, n0, n1, c, l0, eps, delta0, offset, nflag, owned);
          else
            e += contact_stream<3>(sm, n0, n1, c, l0, eps, delta0, offset, nflag, owned);
          tested += 2.0 * K * (owned - nflag);
          counted = owned - nflag;
          if (nflag) search(n0, n1, true);
          // owned layers outside the stream (the ends of the filament)
          search(a, n0);
          search(n1, b);
        } else {
          search(a, b);
        }
        if (counted) {
          const double mean = (offset + rest) / counted;
          centre[w] = (signed char) std::max(-2.0, std::min(2.0, std::round(mean)));
        }
        halfwidth[w] = (signed char) (16 * nflag > owned ? std::min(K + 1, 3) : K);
      }
    }
  }
  if (vflag_global) tally_virial();
  // forces on ghost segment ends go back to their owners
  comm->reverse_comm(this);
  energy_local = e;
  stats_local[0] = tested;
  stats_local[1] = widened;
  stats_local[2] = searched;
  energy_valid = false;
}

// The virial sum_k x_k (x) f_k of this rank's contacts, over its local and ghost vertices
// before the ghosts' forces go to their owners: each contact's forces (on vertex (i, n) and the
// two ends of its closest segment) sum to zero, so this is the sum over the contacts of
// -d (x) g, with d the vertex minus its closest point and g the force on the segment; with no
// periodic boundary every vertex appears once on a rank. The forces are in-plane (E_coh does
// not depend on z: heights are n l0), so the zz, xz and yz components are 0.
void FixBundleContact::tally_virial()
{
  double wxx = 0.0, wyy = 0.0, wxy = 0.0;
  for (const Run &r : runs)
    for (int k = 0; k < r.count; ++k) {
      const tagint t = r.vertex + k;
      wxx += X[t] * FX[t];
      wyy += Y[t] * FY[t];
      wxy += X[t] * FY[t];
    }
  virial[0] += wxx;
  virial[1] += wyy;
  virial[3] += wxy;
}

double FixBundleContact::compute_scalar()
{
  if (!energy_valid) {
    MPI_Allreduce(&energy_local, &energy_all, 1, MPI_DOUBLE, MPI_SUM, world);
    MPI_Allreduce(stats_local, stats_all, 3, MPI_DOUBLE, MPI_SUM, world);
    energy_valid = true;
  }
  return energy_all;
}

double FixBundleContact::compute_vector(int index)
{
  compute_scalar();
  // 0: mean segments tested per contact, 1: contacts whose scalar search went past 2 layers,
  // 2: fraction of the contacts left to the scalar search (uncertified by the stream, filament ends),
  // 3: the largest in-plane run of a segment over one layer (Delta0; bundle/minimize's maxrun)
  const double contacts = (double) nbr_list.size() * nlayer;
  if (index == 0) return contacts > 0 ? stats_all[0] / contacts : 0.0;
  if (index == 1) return stats_all[1];
  if (index == 2) return contacts > 0 ? stats_all[2] / contacts : 0.0;
  return largest_run();
}

double FixBundleContact::largest_run() const
{
  // tau_j is filament j's largest run per unit height, the same on every rank (gather)
  const double t = tau.empty() ? 0.0 : *std::max_element(tau.begin(), tau.end());
  return t * l0;
}

int FixBundleContact::pack_reverse_comm(int n, int first, double *buf)
{
  int m = 0;
  for (int k = first; k < first + n; ++k) {
    buf[m++] = FX[touched[k]];
    buf[m++] = FY[touched[k]];
  }
  return m;
}

void FixBundleContact::unpack_reverse_comm(int n, int *list, double *buf)
{
  int m = 0;
  for (int k = 0; k < n; ++k) {
    FX[touched[list[k]]] += buf[m++];
    FY[touched[list[k]]] += buf[m++];
  }
}

double FixBundleContact::memory_usage()
{
  return (double) touched.size() * sizeof(tagint) +
      (double) (nbr_list.size() + nbr_start.size() + 4.0 * nfil) * sizeof(int) + 2.0 * centre.size() +
      (3.0 * nfil + 11.0 * X.size() + 9.0 * nlayer + runs_scratch.size()) * sizeof(double);
}
