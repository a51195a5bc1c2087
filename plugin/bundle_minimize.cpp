#include "bundle_minimize.h"

#include "angle.h"
#include "atom.h"
#include "bond.h"
#include "bundle_precondition.h"
#include "comm.h"
#include "compute.h"
#include "dihedral.h"
#include "domain.h"
#include "error.h"
#include "fix_bundle_contact.h"
#include "force.h"
#include "improper.h"
#include "modify.h"
#include "neighbor.h"
#include "output.h"
#include "pair.h"
#include "platform.h"
#include "simd_clones.h"
#include "update.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

using namespace LAMMPS_NS;

namespace {

constexpr size_t kChunk = 2048;    // vector entries per chunk of the fused passes (L1-resident)

// The vector kernels of the L-BFGS iteration, each compiled for AVX-512, AVX2 and the baseline
// (the clone chosen at load time; plugin/simd_clones.h): the L-BFGS vectors are as long as the
// bundle has coordinates, so these loops are memory- and conversion-bound

// sum_q a_q b_q
LMPBUNDLE_SIMD_CLONES
double kernel_dot(const double *__restrict a, const double *__restrict b, size_t n)
{
  double s = 0.0;
#pragma omp simd reduction(+ : s)
  for (size_t q = 0; q < n; ++q) s += a[q] * b[q];
  return s;
}

// sum_q v_q^2 and max_q |v_q|
LMPBUNDLE_SIMD_CLONES
void kernel_norms(const double *__restrict v, size_t n, double out[2])
{
  double s = 0.0, mx = 0.0;
#pragma omp simd reduction(+ : s) reduction(max : mx)
  for (size_t q = 0; q < n; ++q) {
    s += v[q] * v[q];
    mx = std::max(mx, std::fabs(v[q]));
  }
  out[0] = s;
  out[1] = mx;
}

// the new pair s = xt - x, z = pgt - pg into sn, zn and, with y = gt - g, at the new point:
// out = s.y, s.s, y.y, y.z, s.gt, z.gt, gt.gt, max |gt|
LMPBUNDLE_SIMD_CLONES
void kernel_new_pair(const double *__restrict x, const double *__restrict xt, const double *__restrict g,
                     const double *__restrict gt, const double *__restrict pg, const double *__restrict pgt,
                     double *__restrict sn, double *__restrict zn, size_t n, double out[8])
{
  double sy = 0.0, ss = 0.0, yy = 0.0, yz = 0.0, sg = 0.0, zg = 0.0, gg = 0.0, gmax = 0.0;
#pragma omp simd reduction(+ : sy, ss, yy, yz, sg, zg, gg) reduction(max : gmax)
  for (size_t q = 0; q < n; ++q) {
    const double sv = xt[q] - x[q], yv = gt[q] - g[q], zv = pgt[q] - pg[q], gv = gt[q];
    sn[q] = sv;
    zn[q] = zv;
    sy += sv * yv;
    ss += sv * sv;
    yy += yv * yv;
    yz += yv * zv;
    sg += sv * gv;
    zg += zv * gv;
    gg += gv * gv;
    gmax = std::max(gmax, std::fabs(gv));
  }
  out[0] = sy;
  out[1] = ss;
  out[2] = yy;
  out[3] = yz;
  out[4] = sg;
  out[5] = zg;
  out[6] = gg;
  out[7] = gmax;
}

// over [q0, q1), for a stored pair (sv, zv = P^-1 y) at the new point gt, with y = gt - g of the
// new pair: adds s.gt, z.gt, s.y, z.y to out[0..3] (z.gt = y.P^-1 gt and z.y = y_stored.P^-1 y:
// P^-1 is symmetric, so that y needs no storing)
LMPBUNDLE_SIMD_CLONES
void kernel_products(const double *__restrict sv, const double *__restrict zv, const double *__restrict g,
                     const double *__restrict gt, size_t q0, size_t q1, double out[4])
{
  double sg = 0.0, zg = 0.0, sy = 0.0, zy = 0.0;
#pragma omp simd reduction(+ : sg, zg, sy, zy)
  for (size_t q = q0; q < q1; ++q) {
    const double yv = gt[q] - g[q];
    sg += sv[q] * gt[q];
    zg += zv[q] * gt[q];
    sy += sv[q] * yv;
    zy += zv[q] * yv;
  }
  out[0] += sg;
  out[1] += zg;
  out[2] += sy;
  out[3] += zy;
}

// over [q0, q1): d = -(gamma pg + sum_k (cz_k z_k + cs_k s_k))
LMPBUNDLE_SIMD_CLONES
void kernel_direction(double *__restrict d, const double *__restrict pg, double gamma, const double *const *zs,
                      const double *const *ss, const double *cz, const double *cs, int stored, size_t q0, size_t q1)
{
#pragma omp simd
  for (size_t q = q0; q < q1; ++q) d[q] = gamma * pg[q];
  for (int k = 0; k < stored; ++k) {
    const double *__restrict z = zs[k], *__restrict sv = ss[k];
    const double c1 = cz[k], c2 = cs[k];
#pragma omp simd
    for (size_t q = q0; q < q1; ++q) d[q] += c1 * z[q] + c2 * sv[q];
  }
#pragma omp simd
  for (size_t q = q0; q < q1; ++q) d[q] = -d[q];
}
constexpr double kEpsEnergy = 1e-8;    // LAMMPS's EPS_ENERGY in the energy tolerance
constexpr double kC1 = 1e-4, kC2 = 0.9;    // strong Wolfe conditions
constexpr int kWolfeSteps = 20, kZoomSteps = 10, kHalvings = 30;
// the tilted preconditioner is checked every kRefreshEvery iterations and rebuilt when its slope
// stiffness has changed by more than kRefreshChange (relative): REBUILD_EVERY and
// REBUILD_CHANGE of lmpbundle/minimize/precondition.py
constexpr int kRefreshEvery = 25;
constexpr double kRefreshChange = 0.25;
// the coarse correction (bundle_precondition.h) is measured at the first of those checks that
// keeps P (from the start, or the second after a rebuild of P: while P is still following a
// state that twists up, the correction would be dropped at the next check): forward differences along
// each direction scaled to move a vertex by at most kCoarseStep (Delta0); curvatures below
// kCoarseFloor times the default shift (1e-6 eps; whatever `shift` a deck sets) are left out.
// The soft modes it is for lie at 1e-6 .. 1e-4 eps (7-fold R = 10, L/R = 8, gamma = 1,990:
// 4e-6, 1.7e-5, ...), the symmetries at ~1e-7 eps
constexpr double kCoarseStep = 1e-3;
constexpr double kCoarseFloor = 1e-4;

/* ---------------------------------------------------------------------- */
// Layer blocks and the atoms of this rank: which block entry each local atom is, on which rank.

class AtomMap {
 public:
  AtomMap(LAMMPS *lmp, const LayerBlocks &b) : lmp(lmp), blocks(b)
  {
    owner.resize(b.nlayer);
    for (int r = 0; r < b.nprocs; ++r)
      for (int l = b.start[r]; l < b.start[r + 1]; ++l) owner[l] = r;
  }

  // after LAMMPS (re)built its atom lists; false if the atoms do not fill the blocks exactly once
  bool build()
  {
    Atom *atom = lmp->atom;
    const int np = blocks.nprocs;
    local_atom.clear();
    local_pos.clear();
    std::vector<std::vector<int>> atoms(np), pos(np);
    for (int i = 0; i < atom->nlocal; ++i) {
      const tagint t = atom->tag[i] - 1;
      if (t < 0 || t >= (tagint) blocks.nfil * blocks.nlayer) return fail();
      const int f = (int) (t / blocks.nlayer), l = (int) (t % blocks.nlayer), r = owner[l];
      const int p = f * 2 * blocks.count(r) + (l - blocks.start[r]) * 2;
      if (r == blocks.me) {
        local_atom.push_back(i);
        local_pos.push_back(p);
      } else {
        atoms[r].push_back(i);
        pos[r].push_back(p);
      }
    }
    send_count.assign(np, 0);
    recv_count.assign(np, 0);
    send_atom.clear();
    std::vector<int> send_pos;
    for (int r = 0; r < np; ++r) {
      send_count[r] = (int) atoms[r].size();
      send_atom.insert(send_atom.end(), atoms[r].begin(), atoms[r].end());
      send_pos.insert(send_pos.end(), pos[r].begin(), pos[r].end());
    }
    if (np > 1) MPI_Alltoall(send_count.data(), 1, MPI_INT, recv_count.data(), 1, MPI_INT, lmp->world);
    displs(send_count, send_displ);
    displs(recv_count, recv_displ);
    recv_pos.assign(recv_displ[np], 0);
    if (np > 1)
      MPI_Alltoallv(send_pos.data(), send_count.data(), send_displ.data(), MPI_INT, recv_pos.data(),
                    recv_count.data(), recv_displ.data(), MPI_INT, lmp->world);
    // every entry of this rank's block exactly once
    std::vector<char> seen(blocks.size() / 2, 0);
    int ok = 1;
    for (int p : local_pos) ok &= mark(seen, p);
    for (int p : recv_pos) ok &= mark(seen, p);
    ok &= (local_pos.size() + recv_pos.size() == seen.size());
    int all = 0;
    MPI_Allreduce(&ok, &all, 1, MPI_INT, MPI_MIN, lmp->world);
    return all == 1;
  }

  // block entries (x, y) -> the atoms' x and y: those of `block` or, with d (a line search's
  // trial point), block + alpha d, also stored into xt, in one pass
  void to_atoms(const double *block, const double *d = nullptr, double alpha = 0.0, double *xt = nullptr)
  {
    const auto entry = [&](int p) { return d ? (xt[p] = block[p] + alpha * d[p]) : block[p]; };
    double **x = lmp->atom->x;
    for (size_t k = 0; k < local_atom.size(); ++k) {
      x[local_atom[k]][0] = entry(local_pos[k]);
      x[local_atom[k]][1] = entry(local_pos[k] + 1);
    }
    if (blocks.nprocs == 1) return;
    out.resize(2 * recv_pos.size());
    for (size_t k = 0; k < recv_pos.size(); ++k) {
      out[2 * k] = entry(recv_pos[k]);
      out[2 * k + 1] = entry(recv_pos[k] + 1);
    }
    in.resize(2 * send_atom.size());
    exchange(out, recv_count, recv_displ, in, send_count, send_displ);
    for (size_t k = 0; k < send_atom.size(); ++k) {
      x[send_atom[k]][0] = in[2 * k];
      x[send_atom[k]][1] = in[2 * k + 1];
    }
  }

  // the atoms' x and y positions -> block entries
  void positions(double *block) { gather(lmp->atom->x, 1.0, block); }
  // minus the atoms' x and y forces -> block entries (the gradient); with d, returns the
  // gradient's dot product with d over this rank's block, summed in the same pass
  double gradient(double *block, const double *d = nullptr) { return gather(lmp->atom->f, -1.0, block, d); }

 private:
  LAMMPS *lmp;
  LayerBlocks blocks;
  std::vector<int> owner;                        // rank of each layer
  std::vector<int> local_atom, local_pos;        // local atoms of this rank's block
  std::vector<int> send_atom;                    // local atoms of other blocks, by rank
  std::vector<int> send_count, send_displ;
  std::vector<int> recv_pos, recv_count, recv_displ;    // this block's entries held elsewhere
  std::vector<double> out, in;

  static bool fail() { return false; }
  static int mark(std::vector<char> &seen, int p)
  {
    const size_t e = (size_t) p / 2;
    if (p < 0 || e >= seen.size() || seen[e]) return 0;
    seen[e] = 1;
    return 1;
  }
  static void displs(const std::vector<int> &count, std::vector<int> &displ)
  {
    displ.assign(count.size() + 1, 0);
    for (size_t r = 0; r < count.size(); ++r) displ[r + 1] = displ[r] + count[r];
  }
  // sign * the atoms' (v_x, v_y) -> block entries; with d, returns their dot product with d
  double gather(double **v, double sign, double *block, const double *d = nullptr)
  {
    double sx = 0.0, sy = 0.0;    // the x and the y entries
    const auto put = [&](int p, double vx, double vy) {
      block[p] = vx;
      block[p + 1] = vy;
      if (d) {
        sx += vx * d[p];
        sy += vy * d[p + 1];
      }
    };
    for (size_t k = 0; k < local_atom.size(); ++k) put(local_pos[k], sign * v[local_atom[k]][0], sign * v[local_atom[k]][1]);
    if (blocks.nprocs == 1) return sx + sy;
    out.resize(2 * send_atom.size());
    for (size_t k = 0; k < send_atom.size(); ++k) {
      out[2 * k] = sign * v[send_atom[k]][0];
      out[2 * k + 1] = sign * v[send_atom[k]][1];
    }
    in.resize(2 * recv_pos.size());
    exchange(out, send_count, send_displ, in, recv_count, recv_displ);
    for (size_t k = 0; k < recv_pos.size(); ++k) put(recv_pos[k], in[2 * k], in[2 * k + 1]);
    return sx + sy;
  }

  // pairs of doubles: count[r] pairs to rank r
  void exchange(const std::vector<double> &sbuf, const std::vector<int> &scount, const std::vector<int> &sdispl,
                std::vector<double> &rbuf, const std::vector<int> &rcount, const std::vector<int> &rdispl)
  {
    std::vector<int> sc(scount), sd(sdispl), rc(rcount), rd(rdispl);
    for (auto *v : {&sc, &sd, &rc, &rd})
      for (int &c : *v) c *= 2;
    MPI_Alltoallv(sbuf.data(), sc.data(), sd.data(), MPI_DOUBLE, rbuf.data(), rc.data(), rd.data(), MPI_DOUBLE,
                  lmp->world);
  }
};

/* ---------------------------------------------------------------------- */
// The minimisation: L-BFGS over this rank's layer block, LAMMPS computing the forces.

class Lbfgs : protected Pointers {
 public:
  struct Settings {
    double etol, ftol;
    bigint maxiter, maxeval;
    int memory;
    bool precondition, tilted;    // P^-1 of the straight or tilted bundle, or none
    double shift;    // <= 0: the default
    double maxrun;    // a segment's largest in-plane run over one layer (Delta0) allowed; <= 0: any
    bigint patience;    // stop when maxrun is exceeded at this many checks in a row
    int coarse;    // the coarse correction's Legendre order along z; < 0: none
    double dmax;    // the largest change of a coordinate in one step (Delta0); <= 0: no cap
  };

  Lbfgs(LAMMPS *lmp, FixBundleContact *fix, const Settings &s) : Pointers(lmp), fix(fix), set(s) {}
  void run();

 private:
  FixBundleContact *fix;
  Settings set;
  LayerBlocks blocks;
  std::unique_ptr<AtomMap> map;
  std::unique_ptr<StraightBundlePreconditioner> pre;
  std::unique_ptr<CoarseCorrection> coarse;
  int coarse_builds = 0;
  bigint coarse_evaluations = 0;
  double coarse_floor = 0.0;
  Compute *pe = nullptr;
  size_t n = 0;
  bigint neval = 0;
  // positions, gradient, P^-1 gradient at the current point; the trial point; the direction
  std::vector<double> x, g, pg, xt, gt, pgt, dir;
  double E = 0.0, Et = 0.0;
  // the stored pairs (a ring of memory + 1 slots): s and z = P^-1 y (y itself is not needed: P^-1 is
  // symmetric), the Gram matrices SY[i][j] = s_i.y_j (i older than j, and i = j: all the
  // recursion uses) and YZ[i][j] = y_i.z_j (symmetric), rho_i = 1 / s_i.y_i, and at the current
  // point a_i = s_i.g, b_i = y_i.P^-1 g = z_i.g
  // (double: stored in float32, their rounding stalled the 7-fold minimisations some 1e-6 above
  // the minimum, where the energy falls by 1e-11 per iteration, and stopped them there on the
  // energy tolerance)
  std::vector<std::vector<double>> S, Z;
  std::vector<double> SY, YZ, rho, a, b;
  int stored = 0, newest = -1;
  double time_forces = 0.0, time_preconditioner = 0.0;    // wall time in evaluate() and P^-1

  double omega = 0.0;    // the slope stiffness of the tilted preconditioner
  std::vector<double> next_layer();
  std::vector<double> tilt_weights(double &slope);
  void build_preconditioner(const std::vector<double> &weight, double B, double shift);
  bool refresh_preconditioner(double B, double shift);
  bool build_coarse(bigint it);
  int refreshes = 0;
  bigint capped = 0;    // accepted steps as long as the dmax cap allows

  void setup_blocks();
  void setup_system();
  double energy_forces(bool setup);
  // one counted evaluation at the block positions `at` or, with d, at + alpha d (stored into xt):
  // returns E, the gradient into grad and, with d and slope, grad.d (over all ranks) into *slope
  double evaluate(const double *at, double *grad, const double *d = nullptr, double alpha = 0.0,
                  double *xt = nullptr, double *slope = nullptr);
  void precondition(const std::vector<double> &v, std::vector<double> &out);
  // LAMMPS's energy tolerance between two energies: etol (|a| + |b| + EPS_ENERGY) / 2
  double energy_tolerance(double a, double b) const
  {
    return set.etol * 0.5 * (std::fabs(a) + std::fabs(b) + kEpsEnergy);
  }
  double dot(const std::vector<double> &a, const std::vector<double> &b);
  int slot(int k) const;
  void direction();
  void update_products(double gnorm[2]);
  double longest_step();
  bool wolfe(double dphi0, double amax, double &alpha);
  bool zoom(double dphi0, double alo, double plo, double dlo, double ahi, double phi_hi, double dhi, double &alpha);
  bool backtrack(double dphi0, double amax, double &alpha);
  double trial(double alpha);
};

double Lbfgs::dot(const std::vector<double> &a, const std::vector<double> &b)
{
  double s = kernel_dot(a.data(), b.data(), n), all = 0.0;
  MPI_Allreduce(&s, &all, 1, MPI_DOUBLE, MPI_SUM, world);
  return all;
}

// Layer blocks: the ranks' own layers when each rank owns whole, contiguous layers in rank
// order (LAMMPS's z-decomposition, "processors 1 1 *": then no atom data moves), else an even split.
void Lbfgs::setup_blocks()
{
  const int nf = fix->filaments(), nv = fix->layers();
  blocks.nfil = nf;
  blocks.nlayer = nv;
  blocks.me = comm->me;
  blocks.nprocs = comm->nprocs;
  int mine[3] = {nv, -1, atom->nlocal};    // lowest, highest layer, atoms
  for (int i = 0; i < atom->nlocal; ++i) {
    const int l = (int) ((atom->tag[i] - 1) % nv);
    mine[0] = std::min(mine[0], l);
    mine[1] = std::max(mine[1], l);
  }
  std::vector<int> all(3 * comm->nprocs);
  MPI_Allgather(mine, 3, MPI_INT, all.data(), 3, MPI_INT, world);
  bool whole = true;
  int next = 0;
  blocks.start.assign(comm->nprocs + 1, 0);
  for (int r = 0; r < comm->nprocs; ++r) {
    const int lo = all[3 * r], hi = all[3 * r + 1] + 1, count = all[3 * r + 2];
    if (count == 0) {
      blocks.start[r + 1] = next;
      continue;
    }
    whole = whole && lo == next && count == nf * (hi - lo);
    next = hi;
    blocks.start[r + 1] = next;
  }
  if (!whole || next != nv)
    for (int r = 0; r <= comm->nprocs; ++r) blocks.start[r] = (int) ((long) nv * r / comm->nprocs);
  n = blocks.size();
}

// LAMMPS's set-up of a minimisation: box, ghosts, neighbour and topology lists
void Lbfgs::setup_system()
{
  update->setupflag = 1;
  modify->setup_pre_exchange();
  domain->pbc();
  domain->reset_box();
  comm->setup();
  if (neighbor->style) neighbor->setup_bins();
  comm->exchange();
  if (atom->sortfreq > 0) atom->sort();
  comm->borders();
  domain->image_check();
  domain->box_too_small_check();
  modify->setup_pre_neighbor();
  neighbor->build(1);
  modify->setup_post_neighbor();
  neighbor->ncalls = 0;
  update->setupflag = 0;
}

// One evaluation of LAMMPS's forces at the atoms' positions (as Min::energy_force does);
// `setup`: the first one, the fixes' min_setup (fix bundle/contact resets its windows)
double Lbfgs::energy_forces(bool setup)
{
  const int eflag = 1, vflag = 0;
  bool rebuilt = false;
  if (setup) {
    update->setupflag = 1;
  } else if (neighbor->decide() == 0) {
    comm->forward_comm();
  } else {
    if (modify->n_min_pre_exchange) modify->min_pre_exchange();
    domain->pbc();
    if (domain->box_change) {
      domain->reset_box();
      comm->setup();
      if (neighbor->style) neighbor->setup_bins();
    }
    comm->exchange();
    if (atom->sortfreq > 0 && update->ntimestep >= atom->nextsort) atom->sort();
    comm->borders();
    if (modify->n_min_pre_neighbor) modify->min_pre_neighbor();
    neighbor->build(1);
    if (modify->n_min_post_neighbor) modify->min_post_neighbor();
    rebuilt = true;
  }
  update->eflag_global = update->ntimestep;
  const size_t nall = (size_t) atom->nlocal + atom->nghost;
  if (nall) memset(&atom->f[0][0], 0, 3 * nall * sizeof(double));
  if (setup) modify->setup_pre_force(vflag);
  else if (modify->n_min_pre_force) modify->min_pre_force(vflag);
  if (force->pair && force->pair->compute_flag) force->pair->compute(eflag, vflag);
  if (atom->molecular != Atom::ATOMIC) {
    if (force->bond) force->bond->compute(eflag, vflag);
    if (force->angle) force->angle->compute(eflag, vflag);
    if (force->dihedral) force->dihedral->compute(eflag, vflag);
    if (force->improper) force->improper->compute(eflag, vflag);
  }
  if (setup) modify->setup_pre_reverse(eflag, vflag);
  else if (modify->n_min_pre_reverse) modify->min_pre_reverse(eflag, vflag);
  if (force->newton) comm->reverse_comm();
  if (setup) {
    modify->setup(vflag);
    update->setupflag = 0;
  } else {
    modify->min_post_force(vflag);
  }
  if (rebuilt && !map->build())
    error->all(FLERR, "bundle/minimize: atom IDs do not follow the lmpbundle layout after re-neighbouring");
  return pe->compute_scalar();
}

double Lbfgs::evaluate(const double *at, double *grad, const double *d, double alpha, double *xt, double *slope)
{
  const double t = platform::walltime();
  map->to_atoms(at, d, alpha, xt);
  const double e = energy_forces(false);
  const double local = map->gradient(grad, d);
  ++neval;
  time_forces += platform::walltime() - t;
  if (slope) MPI_Allreduce(&local, slope, 1, MPI_DOUBLE, MPI_SUM, world);
  return e;
}

void Lbfgs::precondition(const std::vector<double> &v, std::vector<double> &out)
{
  if (pre) {
    const double t = platform::walltime();
    pre->apply(v.data(), out.data());
    if (coarse) coarse->add(v.data(), out.data());
    time_preconditioner += platform::walltime() - t;
  } else {
    std::copy(v.begin(), v.begin() + n, out.begin());
  }
}

// slot of the k-th newest stored pair (k = 0: the newest)
int Lbfgs::slot(int k) const
{
  const int ring = set.memory + 1;
  return (newest - k + ring) % ring;
}

// d = -H g for the stored pairs, H0 = gamma P^-1 (gamma = s.y / y.P^-1 y of the newest pair):
// the two-loop recursion of Nocedal & Wright (algorithm 7.4) with its dot products taken from
// the Gram matrices and a_j = s_j.g, b_j = y_j.P^-1 g (update_products), so that P^-1 is
// applied once per iteration (to g; P^-1 y = z is stored) and the stored pairs are read once
void Lbfgs::direction()
{
  const int ring = set.memory + 1;
  std::vector<double> alpha(stored), beta(stored);
  for (int k = 0; k < stored; ++k) {
    const int i = slot(k);
    double sq = a[i];
    for (int kk = 0; kk < k; ++kk) sq -= alpha[kk] * SY[i * ring + slot(kk)];
    alpha[k] = rho[i] * sq;
  }
  const double gamma = stored ? 1.0 / (rho[slot(0)] * YZ[slot(0) * ring + slot(0)]) : 1.0;
  for (int k = stored - 1; k >= 0; --k) {
    const int i = slot(k);
    double yq = b[i];
    for (int kk = 0; kk < stored; ++kk) yq -= alpha[kk] * YZ[i * ring + slot(kk)];
    double yr = gamma * yq;
    for (int kk = k + 1; kk < stored; ++kk) yr += (alpha[kk] - beta[kk]) * SY[slot(kk) * ring + i];
    beta[k] = rho[i] * yr;
  }
  // d = -(gamma P^-1 g + sum_k (-gamma alpha_k z_k + (alpha_k - beta_k) s_k)), in chunks
  std::vector<const double *> zs(stored), ss(stored);
  std::vector<double> cz(stored), cs(stored);
  for (int k = 0; k < stored; ++k) {
    zs[k] = Z[slot(k)].data();
    ss[k] = S[slot(k)].data();
    cz[k] = -gamma * alpha[k];
    cs[k] = alpha[k] - beta[k];
  }
  for (size_t q0 = 0; q0 < n; q0 += kChunk)
    kernel_direction(dir.data(), pg.data(), gamma, zs.data(), ss.data(), cz.data(), cs.data(), stored, q0,
                     std::min(n, q0 + kChunk));
}

// After a step (x, g, pg: old; xt, gt, pgt: new): the pair (s, z) stored if its curvature is
// positive (a ring of memory + 1 slots: the candidate goes into the free one); then, in one pass
// over the pairs kept from before, their Gram entries with the new pair and a_j = s_j.gt,
// b_j = z_j.gt at the new point; |gt| and max |gt_q| into gnorm
void Lbfgs::update_products(double gnorm[2])
{
  const int ring = set.memory + 1, k = (newest + 1) % ring;
  double loc[8], all[8];
  kernel_new_pair(x.data(), xt.data(), g.data(), gt.data(), pg.data(), pgt.data(), S[k].data(), Z[k].data(), n, loc);
  MPI_Allreduce(loc, all, 7, MPI_DOUBLE, MPI_SUM, world);
  MPI_Allreduce(&loc[7], &all[7], 1, MPI_DOUBLE, MPI_MAX, world);
  gnorm[0] = std::sqrt(all[6]);
  gnorm[1] = all[7];
  const bool keep = all[0] > 1e-12 * std::sqrt(all[1]) * std::sqrt(all[2]);    // kinks can break it
  // the pairs from before that stay: all, or all but the oldest when a kept pair fills the ring
  const int old = keep ? std::min(stored, set.memory - 1) : stored;
  std::vector<double> local((size_t) 4 * old, 0.0), sums((size_t) 4 * old, 0.0);
  std::vector<const double *> sj(old), zj(old);
  for (int j = 0; j < old; ++j) {
    sj[j] = S[slot(j)].data();
    zj[j] = Z[slot(j)].data();
  }
  for (size_t q0 = 0; q0 < n; q0 += kChunk) {
    const size_t q1 = std::min(n, q0 + kChunk);
    for (int j = 0; j < old; ++j) kernel_products(sj[j], zj[j], g.data(), gt.data(), q0, q1, &local[(size_t) 4 * j]);
  }
  if (old) MPI_Allreduce(local.data(), sums.data(), 4 * old, MPI_DOUBLE, MPI_SUM, world);
  for (int j = 0; j < old; ++j) {
    const int i = slot(j);
    const double *r = &sums[(size_t) 4 * j];
    a[i] = r[0];
    b[i] = r[1];
    if (keep) {
      SY[i * ring + k] = r[2];
      YZ[i * ring + k] = YZ[k * ring + i] = r[3];
    }
  }
  if (keep) {
    newest = k;
    stored = std::min(stored + 1, set.memory);
    SY[k * ring + k] = all[0];
    YZ[k * ring + k] = all[3];
    rho[k] = 1.0 / all[0];
    a[k] = all[4];
    b[k] = all[5];
  }
}

// E at x + alpha d (into xt, gt, Et); returns the slope gt.d
double Lbfgs::trial(double alpha)
{
  double slope = 0.0;
  Et = evaluate(x.data(), gt.data(), dir.data(), alpha, xt.data(), &slope);
  return slope;
}

// The longest step along dir that dmax allows (as LAMMPS's min_modify dmax: dmax / max_q |dir_q|);
// infinite without a cap
double Lbfgs::longest_step()
{
  if (!(set.dmax > 0.0)) return HUGE_VAL;
  double loc[2], big = 0.0;
  kernel_norms(dir.data(), n, loc);
  MPI_Allreduce(&loc[1], &big, 1, MPI_DOUBLE, MPI_MAX, world);
  return big > 0.0 ? set.dmax / big : HUGE_VAL;
}

// A step with the strong Wolfe conditions (Nocedal & Wright, algorithm 3.5), evaluated last, of
// at most amax: where the energy still falls at amax with sufficient decrease, amax is the step
bool Lbfgs::wolfe(double dphi0, double amax, double &alpha)
{
  double aprev = 0.0, pprev = E, dprev = dphi0, a = std::min(1.0, amax);
  for (int it = 0; it < kWolfeSteps; ++it) {
    const double dphi = trial(a), phi = Et;
    if (!std::isfinite(phi)) return false;
    if (phi > E + kC1 * a * dphi0 || (it > 0 && phi >= pprev)) return zoom(dphi0, aprev, pprev, dprev, a, phi, dphi, alpha);
    if (std::fabs(dphi) <= -kC2 * dphi0) {
      alpha = a;
      return true;
    }
    if (dphi >= 0.0) return zoom(dphi0, a, phi, dphi, aprev, pprev, dprev, alpha);
    if (a >= amax) {
      alpha = a;
      return true;
    }
    aprev = a;
    pprev = phi;
    dprev = dphi;
    a = std::min(2.0 * a, amax);
  }
  return false;
}

// Algorithm 3.6: the bracket [lo, hi] shrinks around a strong-Wolfe step; trial steps at the
// minimum of the cubic through both ends' values and slopes, bisection where that is unsafe
bool Lbfgs::zoom(double dphi0, double alo, double plo, double dlo, double ahi, double phi_hi, double dhi, double &alpha)
{
  for (int it = 0; it < kZoomSteps; ++it) {
    const double width = ahi - alo;
    double a = 0.5 * (alo + ahi);
    const double d1 = dlo + dhi - 3.0 * (plo - phi_hi) / (alo - ahi);
    const double disc = d1 * d1 - dlo * dhi;
    if (disc >= 0.0) {
      const double d2 = (ahi > alo ? 1.0 : -1.0) * std::sqrt(disc);
      const double denom = dhi - dlo + 2.0 * d2;
      if (denom != 0.0) {
        const double c = ahi - width * (dhi + d2 - d1) / denom;
        const double lo = std::min(alo, ahi) + 0.1 * std::fabs(width), hi = std::max(alo, ahi) - 0.1 * std::fabs(width);
        if (std::isfinite(c) && c >= lo && c <= hi) a = c;
      }
    }
    const double dphi = trial(a), phi = Et;
    if (!std::isfinite(phi)) return false;
    if (phi > E + kC1 * a * dphi0 || phi >= plo) {
      ahi = a;
      phi_hi = phi;
      dhi = dphi;
    } else {
      if (std::fabs(dphi) <= -kC2 * dphi0) {
        alpha = a;
        return true;
      }
      if (dphi * (ahi - alo) >= 0.0) {
        ahi = alo;
        phi_hi = plo;
        dhi = dlo;
      }
      alo = a;
      plo = phi;
      dlo = dphi;
    }
  }
  return false;
}

// The first of 1, 1/2, 1/4, ... with sufficient decrease: at a kink of E_coh the curvature
// condition can fail for every step while the energy still decreases
bool Lbfgs::backtrack(double dphi0, double amax, double &alpha)
{
  double a = std::min(1.0, amax);
  for (int it = 0; it < kHalvings; ++it) {
    trial(a);
    if (Et <= E + kC1 * a * dphi0) {
      alpha = a;
      return true;
    }
    a *= 0.5;
  }
  return false;
}

// The first layer of the next non-empty rank's block (x, y per filament; empty on the last):
// with it each rank has every segment that starts on one of its layers
std::vector<double> Lbfgs::next_layer()
{
  const int nf = blocks.nfil, nl = blocks.count(), np = blocks.nprocs;
  std::vector<double> mine(2 * nf, 0.0), all((size_t) 2 * nf * np, 0.0);
  for (int f = 0; f < nf && nl > 0; ++f) {
    mine[2 * f] = x[(size_t) f * 2 * nl];
    mine[2 * f + 1] = x[(size_t) f * 2 * nl + 1];
  }
  MPI_Allgather(mine.data(), 2 * nf, MPI_DOUBLE, all.data(), 2 * nf, MPI_DOUBLE, world);
  for (int r = blocks.me + 1; r < np; ++r)
    if (blocks.count(r) > 0) return std::vector<double>(all.begin() + 2 * nf * r, all.begin() + 2 * nf * (r + 1));
  return {};
}

// The tilted preconditioner's per-filament weights at x, and its slope stiffness into `slope` (the same
// quantities as lmpbundle/minimize/precondition.py, on any number of ranks):
// C_f = (1 + t_f^2)^(-3/2), t_f the rms slope of filament f's segments (the bending stiffness of
// a segment tilted by t_f, relative to a straight one), and omega = the mean over filaments of
// (eps / 4) sum over f's neighbours j of <(Delta . t)^2> / l0^2, <> over f's segments,
// Delta = x_f - x_j at the segment's lower layer, t its slope
std::vector<double> Lbfgs::tilt_weights(double &slope)
{
  const int nf = blocks.nfil, nl = blocks.count();
  const double l0 = fix->spacing();
  const std::vector<double> next = next_layer();
  const std::vector<int> &start = fix->neighbour_start(), &list = fix->neighbour_list();
  // per filament: sum of t^2, sum of (Delta . t)^2 over its neighbours, segments
  std::vector<double> loc(3 * nf, 0.0), all(3 * nf, 0.0), weight(nf, 1.0);
  const int segments = next.empty() ? nl - 1 : nl;
  for (int f = 0; f < nf; ++f)
    for (int l = 0; l < segments; ++l) {
      const double *p = &x[(size_t) f * 2 * nl + 2 * l];
      const double *q = l + 1 < nl ? p + 2 : &next[2 * f];
      const double tx = (q[0] - p[0]) / l0, ty = (q[1] - p[1]) / l0;
      double a = 0.0;
      for (int k = start[f]; k < start[f + 1]; ++k) {
        const double *o = &x[(size_t) list[k] * 2 * nl + 2 * l];
        const double proj = (p[0] - o[0]) * tx + (p[1] - o[1]) * ty;
        a += proj * proj;
      }
      loc[3 * f] += tx * tx + ty * ty;
      loc[3 * f + 1] += a;
      loc[3 * f + 2] += 1.0;
    }
  MPI_Allreduce(loc.data(), all.data(), 3 * nf, MPI_DOUBLE, MPI_SUM, world);
  double w = 0.0;
  for (int f = 0; f < nf; ++f)
    if (all[3 * f + 2] > 0.0) {
      weight[f] = std::pow(1.0 + all[3 * f] / all[3 * f + 2], -1.5);
      w += all[3 * f + 1] / all[3 * f + 2];
    }
  slope = nf > 0 ? 0.25 * fix->cohesion() * w / nf / (l0 * l0) : 0.0;
  return weight;
}

void Lbfgs::build_preconditioner(const std::vector<double> &weight, double B, double shift)
{
  try {
    pre = std::make_unique<StraightBundlePreconditioner>(world, blocks, fix->neighbour_start(), fix->neighbour_list(),
                                                         weight, fix->cohesion(), shift);
  } catch (std::exception &e) {
    error->all(FLERR, "bundle/minimize: {}", e.what());
  }
  pre->set_bending(B, fix->spacing(), omega);
}

// The tilted preconditioner at the current point if its slope stiffness has moved by more than
// kRefreshChange since it was built (a minimisation from a weakly twisted seed that twists up);
// true if it was rebuilt. The stored pairs are cleared (they fit the old P; keeping them with z
// taken anew needed more evaluations: 975 against 676 on the 7-fold case of docs/benchmarks.md)
bool Lbfgs::refresh_preconditioner(double B, double shift)
{
  double fresh = 0.0;
  const std::vector<double> weight = tilt_weights(fresh);
  if (std::fabs(fresh - omega) <= kRefreshChange * std::max(omega, shift)) return false;
  omega = fresh;
  if (comm->me == 0)
    utils::logmesg(lmp, "  bundle/minimize: preconditioner rebuilt, slope stiffness {:.8g}\n", omega);
  build_preconditioner(weight, B, shift);
  ++refreshes;
  stored = 0;
  coarse.reset();    // measured with the old P's state; built again at a later check
  precondition(g, pg);
  return true;
}

// The coarse correction at the current point x (gradient g): Z^T H Z from one evaluation per
// direction, H z_j ~ (grad E(x + h z_j) - g) / h. False (and nothing changed) if the evaluations
// left would not cover it; else the stored pairs are cleared (they fit the P^-1 before it) and
// the atoms hold the last of those evaluations
bool Lbfgs::build_coarse(bigint it)
{
  const int k = CoarseCorrection::directions(set.coarse);
  if (neval + k >= set.maxeval) return false;
  auto c = std::make_unique<CoarseCorrection>(world, blocks, x.data(), set.coarse);
  std::vector<double> zj(n), zhz((size_t) k * k, 0.0);
  for (int j = 0; j < k; ++j) {
    c->column(j, zj.data());
    double loc[2], top = 0.0;
    kernel_norms(zj.data(), n, loc);
    MPI_Allreduce(&loc[1], &top, 1, MPI_DOUBLE, MPI_MAX, world);
    if (!(top > 0.0)) continue;    // no such direction (a dependent one: Z^T Z drops it)
    const double h = kCoarseStep / top;
    evaluate(x.data(), gt.data(), zj.data(), h, xt.data());
    ++coarse_evaluations;
    for (size_t q = 0; q < n; ++q) gt[q] = (gt[q] - g[q]) / h;
    const std::vector<double> hz = c->project(gt.data());
    for (int i = 0; i < k; ++i) zhz[(size_t) i * k + j] = hz[i];
  }
  double range[2];
  int kept = 0;
  try {
    kept = c->set_curvature(zhz, coarse_floor, range);
  } catch (std::exception &e) {
    error->all(FLERR, "bundle/minimize: {}", e.what());
  }
  coarse = std::move(c);
  ++coarse_builds;
  stored = 0;
  precondition(g, pg);
  if (comm->me == 0)
    utils::logmesg(lmp, "  bundle/minimize: coarse correction at iteration {}: {} directions, {} kept, curvatures "
                   "{:.9g} .. {:.9g}\n", it, k, kept, range[0], range[1]);
  return true;
}

void Lbfgs::run()
{
  const double t0 = platform::walltime();
  pe = modify->get_compute_by_id("thermo_pe");
  if (!pe) error->all(FLERR, "bundle/minimize: no thermo_pe compute");
  setup_system();
  setup_blocks();
  map = std::make_unique<AtomMap>(lmp, blocks);
  if (!map->build())
    error->all(FLERR, "bundle/minimize: atom IDs do not follow the lmpbundle layout (ID = (filament - 1) N_v + "
               "layer + 1 for N_f = {} filaments of N_v = {} layers)", blocks.nfil, blocks.nlayer);
  for (auto *v : {&x, &g, &pg, &xt, &gt, &pgt, &dir}) v->assign(n, 0.0);
  double B = 0.0, shift = 0.0;
  const double eps = fix->cohesion(), l0 = fix->spacing();
  if (set.precondition) {
    int dim = 0;
    const bool known = force->angle && (utils::strmatch(force->angle_style, "^bundle/bend$") ||
                                        utils::strmatch(force->angle_style, "^cosine$"));
    auto *k = known ? (double *) force->angle->extract("k", dim) : nullptr;
    if (!k || dim != 1)
      error->all(FLERR, "bundle/minimize precondition: angle style {} is not one of lmpbundle's "
                 "bending variants (allowed: bundle/bend, cosine; or precondition none)",
                 force->angle ? force->angle_style : "none");
    if (atom->nangletypes != 1)
      error->all(FLERR, "bundle/minimize precondition: {} angle types (allowed: 1)", atom->nangletypes);
    // bundle/bend: K = B; cosine: K = B / l0 (lmpbundle's two bending variants)
    B = utils::strmatch(force->angle_style, "^bundle/bend") ? k[1] : k[1] * l0;
    const double default_shift = eps > 0.0 ? 0.01 * eps : 0.01 * B / (l0 * l0 * l0);
    shift = set.shift > 0.0 ? set.shift : default_shift;
    coarse_floor = kCoarseFloor * default_shift;
    if (!(shift > 0.0))
      error->all(FLERR, "bundle/minimize: preconditioner shift = {} (allowed: > 0; set shift, or eps > 0)", shift);
    map->positions(x.data());
    build_preconditioner(set.tilted ? tilt_weights(omega) : std::vector<double>(blocks.nfil, 1.0), B, shift);
  }
  const double omega_start = omega;
  bigint last_refresh = -kRefreshEvery;    // the iteration P was last rebuilt at (the start: as if one check before)
  const int m = set.memory;
  S.assign(m + 1, std::vector<double>(n));
  Z.assign(m + 1, std::vector<double>(n));
  SY.assign((size_t) (m + 1) * (m + 1), 0.0);
  YZ.assign((size_t) (m + 1) * (m + 1), 0.0);
  for (auto *v : {&rho, &a, &b}) v->assign(m + 1, 0.0);

  // the start: positions from the atoms, the first evaluation with the fixes' set-up
  map->positions(x.data());
  E = energy_forces(true);
  map->gradient(g.data());
  neval = 1;
  const double E0 = E;
  double fn[2];
  auto norms = [&](const std::vector<double> &v, double out[2]) {
    double loc[2], r[2];
    kernel_norms(v.data(), n, loc);
    MPI_Allreduce(&loc[0], &r[0], 1, MPI_DOUBLE, MPI_SUM, world);
    MPI_Allreduce(&loc[1], &r[1], 1, MPI_DOUBLE, MPI_MAX, world);
    out[0] = std::sqrt(r[0]);
    out[1] = r[1];
  };
  norms(g, fn);
  const double fnorm0 = fn[0], fmax0 = fn[1];
  precondition(g, pg);

  std::string stop;
  bigint it = 0;
  double Eprev = E, alpha = 0.0;
  bool atoms_at_x = true;
  // the fix's largest run is that of the last evaluation: the start here, the accepted step below
  // (after a coarse correction was measured, its last difference, within kCoarseStep of x);
  // a run beyond maxrun stops the minimisation only once it has lasted `patience` checks (the
  // first steps from a strained start may cross it on their way)
  bigint beyond = 0;
  const auto too_far = [&] {
    beyond = set.maxrun > 0.0 && fix->largest_run() > set.maxrun ? beyond + 1 : 0;
    return beyond >= set.patience && beyond > 0;
  };
  if (too_far())
    stop = "max run";
  else if (fn[0] <= set.ftol)
    stop = "force tolerance";
  const int every = output->thermo_every;
  while (stop.empty()) {
    if (it >= set.maxiter) { stop = "max iterations"; break; }
    if (neval >= set.maxeval) { stop = "max force evaluations"; break; }
    bool ok = false;
    int attempt = 0;
    double steepest = 0.0;    // g.P^-1 g: minus the slope of the energy along -P^-1 grad E
    for (; attempt < 3 && !ok; ++attempt) {
      if (attempt > 0) stored = 0;    // start afresh along -P^-1 grad E
      direction();
      const double dphi0 = dot(g, dir);
      if (attempt > 0) steepest = std::max(0.0, -dphi0);
      if (!(dphi0 < 0.0)) continue;    // lost descent in the last bits
      const double amax = longest_step();
      ok = attempt < 2 ? wolfe(dphi0, amax, alpha) : backtrack(dphi0, amax, alpha);
      if (ok && alpha >= amax) ++capped;
      atoms_at_x = false;
    }
    if (!ok) {
      // the full step along -P^-1 grad E would change E by about g.P^-1 g (P the Hessian's
      // model): within the energy tolerance, no step can pass the energy test by more than its
      // rounding, and the minimum is reached to etol (a converged stop); else a failure
      const double tolerance = energy_tolerance(E, E);
      stop = steepest <= tolerance ? "linesearch at energy tolerance" : "linesearch failed";
      if (comm->me == 0)
        utils::logmesg(lmp, "  bundle/minimize: no step lowers E along -P^-1 grad E: g.P^-1 g = {:.6g}, energy "
                       "tolerance {:.6g}, |grad E| {:.6g}\n", steepest, tolerance, fn[0]);
      break;
    }
    const bool backtracked = attempt == 3;
    // the accepted step is the last evaluation: xt, gt, Et
    precondition(gt, pgt);
    update_products(fn);
    x.swap(xt);
    g.swap(gt);
    pg.swap(pgt);
    Eprev = E;
    E = Et;
    atoms_at_x = true;
    ++it;
    ++update->ntimestep;
    // (the energy test waits for a step with the new P: the first after clearing is a short one)
    bool rebuilt = false;
    if (pre && it % kRefreshEvery == 0) {
      rebuilt = set.tilted && refresh_preconditioner(B, shift);
      if (rebuilt) last_refresh = it;
      if (!rebuilt && set.coarse >= 0 && !coarse && it - last_refresh >= 2 * kRefreshEvery &&
          build_coarse(it)) {
        rebuilt = true;
        atoms_at_x = false;
      }
    }
    if (every > 0 && it % every == 0) {
      utils::logmesg(lmp, "  bundle/minimize: iteration {} E {:.17g} fnorm {:.6g} evaluations {} time {:.6f}\n", it, E,
                     fn[0], neval, platform::walltime() - t0);
      // as LAMMPS's thermo output does: the progress shows in the log file as it happens
      if (comm->me == 0 && logfile) fflush(logfile);
      if (comm->me == 0 && screen) fflush(screen);
    }
    if (too_far())
      stop = "max run";
    else if (fn[0] <= set.ftol)
      stop = "force tolerance";
    else if (!backtracked && !rebuilt && std::fabs(E - Eprev) <= energy_tolerance(E, Eprev))
      stop = "energy tolerance";
  }
  if (!atoms_at_x) {    // the atoms hold the last trial: put back the minimum (not counted)
    map->to_atoms(x.data());
    E = energy_forces(false);
    map->gradient(g.data());
  }
  norms(g, fn);
  update->eflag_global = update->ntimestep;    // the energies tallied last are those of the minimum
  const std::string preconditioner = !pre        ? std::string("none")
                                     : set.tilted ? fmt::format("tilted, slope stiffness {:.8g}, rebuilt {} times, last {:.8g}",
                                                                omega_start, refreshes, omega)
                                                  : std::string("straight");
  if (comm->me == 0)
    utils::logmesg(lmp,
                   "Minimization stats:\n"
                   "  Stopping criterion = {}\n"
                   "  Energy initial, next-to-last, final = \n"
                   "    {:25.17g} {:25.17g} {:25.17g}\n"
                   "  Search direction = preconditioned L-BFGS (bundle/minimize, memory {}, precondition {})\n"
                   "  Iterations, force evaluations = {} {}\n\n"
                   "  Force two-norm initial, final = {:.17g} {:.17g}\n"
                   "  Force max component initial, final = {:.17g} {:.17g}\n"
                   "  Final line search alpha = {:.17g}\n"
                   "  Time in force evaluations, preconditioner, the rest (s) = {:.6g} {:.6g} {:.6g}\n"
                   "  Coarse correction = {}\n"
                   "  Step cap dmax = {}\n\n"
                   "  Neighbor list builds = {}\n\n"
                   "Loop time of {:.6g} on {} procs for {} steps with {} atoms\n\n",
                   stop, E0, Eprev, E, set.memory, preconditioner, it, neval,
                   fnorm0, fn[0], fmax0,
                   fn[1], alpha, time_forces, time_preconditioner,
                   platform::walltime() - t0 - time_forces - time_preconditioner,
                   set.coarse < 0 || !pre ? std::string("none")
                                          : fmt::format("order {}, built {} times, {} evaluations", set.coarse,
                                                        coarse_builds, coarse_evaluations),
                   set.dmax > 0.0 ? fmt::format("{:.8g}, {} steps capped", set.dmax, capped) : std::string("none"),
                   neighbor->ncalls,
                   platform::walltime() - t0, comm->nprocs, it, atom->natoms);
}

}    // namespace

/* ---------------------------------------------------------------------- */

void BundleMinimize::command(int narg, char **arg)
{
  if (narg < 4)
    error->all(FLERR, "Illegal bundle/minimize command: bundle/minimize etol ftol maxiter maxeval "
               "[memory M] [precondition tilted|straight|none] [coarse K|none] [shift S] [maxrun R] [patience N] [dmax D]");
  if (domain->box_exist == 0) error->all(FLERR, "bundle/minimize command before simulation box is defined");
  Lbfgs::Settings s;
  s.etol = utils::numeric(FLERR, arg[0], false, lmp);
  s.ftol = utils::numeric(FLERR, arg[1], false, lmp);
  s.maxiter = utils::bnumeric(FLERR, arg[2], false, lmp);
  s.maxeval = utils::bnumeric(FLERR, arg[3], false, lmp);
  s.memory = 8;
  s.precondition = true;
  s.tilted = true;
  s.shift = 0.0;
  s.maxrun = 0.0;
  s.patience = 1;
  s.coarse = 4;
  s.dmax = 0.0;
  if (!(s.etol >= 0.0 && s.etol < 1.0)) error->all(FLERR, "bundle/minimize: etol = {} (allowed: 0 <= etol < 1)", s.etol);
  if (!(s.ftol >= 0.0)) error->all(FLERR, "bundle/minimize: ftol = {} (allowed: ftol >= 0)", s.ftol);
  if (s.maxiter < 0) error->all(FLERR, "bundle/minimize: maxiter = {} (allowed: >= 0)", s.maxiter);
  if (s.maxeval < 1) error->all(FLERR, "bundle/minimize: maxeval = {} (allowed: >= 1)", s.maxeval);
  for (int iarg = 4; iarg < narg; iarg += 2) {
    const std::string key = arg[iarg];
    if (iarg + 1 >= narg) error->all(FLERR, "bundle/minimize: keyword {} needs a value", key);
    if (key == "memory") {
      s.memory = utils::inumeric(FLERR, arg[iarg + 1], false, lmp);
      if (s.memory < 1 || s.memory > 100)
        error->all(FLERR, "bundle/minimize: memory = {} (allowed: an integer 1 .. 100)", s.memory);
    } else if (key == "precondition") {
      const std::string v = arg[iarg + 1];
      if (v != "tilted" && v != "straight" && v != "none")
        error->all(FLERR, "bundle/minimize: precondition = {} (allowed: tilted, straight, none)", v);
      s.precondition = v != "none";
      s.tilted = v == "tilted";
    } else if (key == "coarse") {
      const std::string v = arg[iarg + 1];
      if (v == "none") {
        s.coarse = -1;
      } else {
        s.coarse = utils::is_integer(v) && v[0] != '-' && v.size() <= 2 ? std::stoi(v) : -1;
        if (s.coarse < 0 || s.coarse > 16)
          error->all(FLERR, "bundle/minimize: coarse = {} (allowed: none or an integer 0 .. 16)", v);
      }
    } else if (key == "shift") {
      s.shift = utils::numeric(FLERR, arg[iarg + 1], false, lmp);
      if (!(s.shift > 0.0)) error->all(FLERR, "bundle/minimize: shift = {} (allowed: > 0)", s.shift);
    } else if (key == "maxrun") {
      s.maxrun = utils::numeric(FLERR, arg[iarg + 1], false, lmp);
      if (!(s.maxrun > 0.0)) error->all(FLERR, "bundle/minimize: maxrun = {} (allowed: > 0, in Delta0)", s.maxrun);
    } else if (key == "dmax") {
      s.dmax = utils::numeric(FLERR, arg[iarg + 1], false, lmp);
      if (!(s.dmax > 0.0)) error->all(FLERR, "bundle/minimize: dmax = {} (allowed: > 0, in Delta0)", s.dmax);
    } else if (key == "patience") {
      s.patience = utils::bnumeric(FLERR, arg[iarg + 1], false, lmp);
      if (s.patience < 1) error->all(FLERR, "bundle/minimize: patience = {} (allowed: an integer >= 1)", s.patience);
    } else {
      error->all(FLERR, "bundle/minimize: unknown keyword {} (allowed: memory, precondition, coarse, shift, "
                 "maxrun, patience, dmax)", key);
    }
  }
  auto fixes = modify->get_fix_by_style("^bundle/contact$");
  if (fixes.size() != 1)
    error->all(FLERR, "bundle/minimize needs exactly one fix bundle/contact (the bundle's layout), found {}",
               fixes.size());
  if (domain->triclinic) error->all(FLERR, "bundle/minimize: triclinic boxes are not supported");
  if (force->kspace) error->all(FLERR, "bundle/minimize: kspace styles are not supported");
  auto *fix = dynamic_cast<FixBundleContact *>(fixes[0]);
  if (!fix) error->all(FLERR, "bundle/minimize: fix {} is not lmpbundle's bundle/contact", fixes[0]->id);

  // LAMMPS's initialisation of styles, fixes, computes and neighbour lists (with whichflag 0:
  // neither an integrator nor LAMMPS's own minimizer is set up), then the fixes see a
  // minimisation (min_setup, min_post_force)
  update->whichflag = 0;
  update->nsteps = s.maxiter;
  update->beginstep = update->firststep = update->ntimestep;
  update->endstep = update->laststep = update->firststep + s.maxiter;
  lmp->init();
  update->whichflag = 2;
  if (fix->spacing() <= 0.0) error->all(FLERR, "bundle/minimize: fix bundle/contact has no layer spacing");
  Lbfgs(lmp, fix, s).run();
  modify->post_run();
  update->whichflag = 0;
  update->firststep = update->laststep = 0;
  update->beginstep = update->endstep = 0;
}
