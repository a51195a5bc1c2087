#include "angle_bundle_bend.h"

#include "atom.h"
#include "comm.h"
#include "domain.h"
#include "error.h"
#include "force.h"
#include "memory.h"
#include "neighbor.h"
#include "simd_clones.h"

#include <cmath>
#include <cstring>

using namespace LAMMPS_NS;

AngleBundleBend::AngleBundleBend(LAMMPS *lmp) : Angle(lmp), k(nullptr), chains_built_at(-1), chains_built_n(-1) {}

AngleBundleBend::~AngleBundleBend()
{
  if (allocated) {
    memory->destroy(setflag);
    memory->destroy(k);
  }
}

namespace {

// One angle q from a = x1 - x2 (length r1) and b = x3 - x2 (length r2): the forces on atoms 1
// and 3 into rows[0..5][q] (f1x f1y f1z f3x f3y f3z; atom 2 takes minus their sum); returns the
// energy K (1 + cos) / r1. Inlined into the vectorised loops below.
inline __attribute__((always_inline)) double bend_angle(double ax, double ay, double az, double bx, double by,
                                                        double bz, double r1, double r2, double K,
                                                        double *const *rows, int q)
{
  const double i12 = 1.0 / (r1 * r2), i1r = r2 * i12, i2r = r1 * i12;    // 1/(r1 r2), 1/r1, 1/r2
  const double c = (ax * bx + ay * by + az * bz) * i12;
  // dE/da = K [ (b/(r1 r2) - c a/r1^2) / r1 - (1 + c) a / r1^3 ],  dE/db = K/r1 (a/(r1 r2) - c b/r2^2)
  const double Ki1 = K * i1r, s1 = Ki1 * i12;
  const double s2 = -Ki1 * (2.0 * c + 1.0) * i1r * i1r, s4 = -Ki1 * c * i2r * i2r;
  rows[0][q] = -(s1 * bx + s2 * ax);
  rows[1][q] = -(s1 * by + s2 * ay);
  rows[2][q] = -(s1 * bz + s2 * az);
  rows[3][q] = -(s1 * ax + s4 * bx);
  rows[4][q] = -(s1 * ay + s4 * by);
  rows[5][q] = -(s1 * az + s4 * bz);
  return K * (1.0 + c) * i1r;
}

// Forces on atoms 1 and 3 of every angle in the list (atom 2 takes minus their sum) and the
// energies, into the per-angle rows of `out` (f1x f1y f1z f3x f3y f3z e). Reads the angle list
// (4 ints per angle) and positions (3 doubles per atom) as flat arrays; no stores into atoms,
// so that the loop vectorises (gathers), one clone per instruction set.
LMPBUNDLE_SIMD_CLONES
void bend_forces(int nangle, const int *al, const double *x, const double *k, double *out)
{
  double *__restrict f1x = out, *__restrict f1y = out + nangle, *__restrict f1z = out + 2 * nangle;
  double *__restrict f3x = out + 3 * nangle, *__restrict f3y = out + 4 * nangle, *__restrict f3z = out + 5 * nangle;
  double *__restrict en = out + 6 * nangle;
  double *const fr[6] = {f1x, f1y, f1z, f3x, f3y, f3z};
#pragma GCC ivdep
  for (int q = 0; q < nangle; ++q) {
    const int i1 = 3 * al[4 * q], i2 = 3 * al[4 * q + 1], i3 = 3 * al[4 * q + 2];
    const double K = k[al[4 * q + 3]];
    // a = x1 - x2 = -e_{n-1}, b = x3 - x2 = e_n
    const double ax = x[i1] - x[i2], ay = x[i1 + 1] - x[i2 + 1], az = x[i1 + 2] - x[i2 + 2];
    const double bx = x[i3] - x[i2], by = x[i3 + 1] - x[i2 + 1], bz = x[i3 + 2] - x[i2 + 2];
    const double r1 = sqrt(ax * ax + ay * ay + az * az), r2 = sqrt(bx * bx + by * by + bz * bz);
    en[q] = bend_angle(ax, ay, az, bx, by, bz, r1, r2, K, fr, q);
  }
}

// The angles (a - 1, a, a + 1) of one chain, a = 0 .. n - 1 counted from the atom that x and f
// point to (so atoms -1 .. n are used), all with coefficient K: the segment vectors and lengths
// once per segment, the forces on atoms 1 and 3 of each angle into rows (f1x f1y f1z f3x f3y f3z,
// each of n + 4 entries, angle q at q + 2, zero beyond), then each atom's net force added to f.
// Contiguous loads and stores only (no gathers), so that all three loops vectorise. Returns the
// energy. `seg` holds 4 rows of n + 1 (segment x, y, z, length).
LMPBUNDLE_SIMD_CLONES
double bend_chain(int n, const double *x, double K, double *f, double *seg, double *rows)
{
  double *__restrict sx = seg, *__restrict sy = seg + (n + 1), *__restrict sz = seg + 2 * (n + 1);
  double *__restrict sr = seg + 3 * (n + 1);
  // segment s from atom s - 1 to atom s, s = 0 .. n
#pragma GCC ivdep
  for (int s = 0; s <= n; ++s) {
    const double dx = x[3 * s] - x[3 * s - 3], dy = x[3 * s + 1] - x[3 * s - 2], dz = x[3 * s + 2] - x[3 * s - 1];
    sx[s] = dx;
    sy[s] = dy;
    sz[s] = dz;
    sr[s] = sqrt(dx * dx + dy * dy + dz * dz);
  }
  const int w = n + 4;
  double *__restrict f1x = rows + 2, *__restrict f1y = rows + w + 2, *__restrict f1z = rows + 2 * w + 2;
  double *__restrict f3x = rows + 3 * w + 2, *__restrict f3y = rows + 4 * w + 2, *__restrict f3z = rows + 5 * w + 2;
  for (double *row : {f1x, f1y, f1z, f3x, f3y, f3z}) row[-2] = row[-1] = row[n] = row[n + 1] = 0.0;
  double *const fr[6] = {f1x, f1y, f1z, f3x, f3y, f3z};
  double energy = 0.0;
  // angle q: a = x_{q-1} - x_q = -(segment q), b = x_{q+1} - x_q = segment q + 1
#pragma omp simd reduction(+ : energy)
  for (int q = 0; q < n; ++q) {
    energy += bend_angle(-sx[q], -sy[q], -sz[q], sx[q + 1], sy[q + 1], sz[q + 1], sr[q], sr[q + 1], K, fr, q);
  }
  // atom p is atom 1 of angle p + 1, atom 2 of angle p and atom 3 of angle p - 1
#pragma GCC ivdep
  for (int p = -1; p <= n; ++p) {
    f[3 * p] += f1x[p + 1] - (f1x[p] + f3x[p]) + f3x[p - 1];
    f[3 * p + 1] += f1y[p + 1] - (f1y[p] + f3y[p]) + f3y[p - 1];
    f[3 * p + 2] += f1z[p + 1] - (f1z[p] + f3z[p]) + f3z[p - 1];
  }
  return energy;
}

}    // namespace

// Chains: maximal runs of the angle list whose angles are (a - 1, a, a + 1) for consecutive local
// or ghost indices a, of one type (with newton_bond every angle is listed once, at its
// central atom, so a bead-chain filament owned by one rank is one run); the other angles are
// kept in `rest`. Rebuilt only when LAMMPS rebuilt its lists.
void AngleBundleBend::find_chains()
{
  int **anglelist = neighbor->anglelist;
  const int nanglelist = neighbor->nanglelist;
  chains.clear();
  rest.clear();
  int q = 0;
  while (q < nanglelist) {
    const int *a = anglelist[q];
    int end = q + 1;
    if (force->newton_bond && a[0] == a[1] - 1 && a[2] == a[1] + 1)
      while (end < nanglelist) {
        const int *b = anglelist[end];
        if (b[1] != a[1] + (end - q) || b[0] != b[1] - 1 || b[2] != b[1] + 1 || b[3] != a[3]) break;
        ++end;
      }
    if (end - q >= kMinChain) {
      chains.push_back({q, end - q});
    } else {
      for (int r = q; r < end; ++r) rest.insert(rest.end(), anglelist[r], anglelist[r] + 4);
    }
    q = end;
  }
  chains_built_at = neighbor->ncalls;
  chains_built_n = nanglelist;
}

void AngleBundleBend::compute(int eflag, int vflag)
{
  ev_init(eflag, vflag);
  const int nanglelist = neighbor->nanglelist;
  if (nanglelist == 0) return;
  if (neighbor->ncalls != chains_built_at || nanglelist != chains_built_n) find_chains();
  double **x = atom->x;
  double **f = atom->f;
  int **anglelist = neighbor->anglelist;
  const int nlocal = atom->nlocal;
  const int newton_bond = force->newton_bond;
  // the energy of a chain is its sum unless per-atom energies or the virial are wanted
  const bool tally_each = evflag && (eflag_atom || vflag_either);

  for (const Chain &ch : chains) {
    const int n = ch.count, first = anglelist[ch.first][1];
    const double K = k[anglelist[ch.first][3]];
    if ((size_t) 4 * (n + 1) + 6 * (n + 4) > scratch.size()) scratch.resize((size_t) 4 * (n + 1) + 6 * (n + 4));
    double *seg = scratch.data(), *rows = seg + 4 * (n + 1);
    const double e = bend_chain(n, x[first], K, f[first], seg, rows);
    if (evflag && !tally_each) {
      if (eflag_global) energy += e;
    } else if (tally_each) {
      const int w = n + 4;
      for (int q = 0; q < n; ++q) {
        const int *a = anglelist[ch.first + q];
        double f1[3] = {rows[q + 2], rows[w + q + 2], rows[2 * w + q + 2]};
        double f3[3] = {rows[3 * w + q + 2], rows[4 * w + q + 2], rows[5 * w + q + 2]};
        const double *sq = seg + q, *sn = seg + q + 1;
        const double r1 = sq[3 * (n + 1)], r2 = sn[3 * (n + 1)];
        const double c = -(sq[0] * sn[0] + sq[n + 1] * sn[n + 1] + sq[2 * (n + 1)] * sn[2 * (n + 1)]) / (r1 * r2);
        ev_tally(a[0], a[1], a[2], nlocal, newton_bond, K * (1.0 + c) / r1, f1, f3, -sq[0], -sq[n + 1],
                 -sq[2 * (n + 1)], sn[0], sn[n + 1], sn[2 * (n + 1)]);
      }
    }
  }
  if (rest.empty()) return;

  const int nrest = (int) rest.size() / 4;
  if ((size_t) 7 * nrest > scratch.size()) scratch.resize((size_t) 7 * nrest);
  bend_forces(nrest, rest.data(), x[0], k, scratch.data());
  const double *f1x = scratch.data(), *f1y = f1x + nrest, *f1z = f1x + 2 * nrest;
  const double *f3x = f1x + 3 * nrest, *f3y = f1x + 4 * nrest, *f3z = f1x + 5 * nrest;
  const double *en = f1x + 6 * nrest;
  for (int q = 0; q < nrest; ++q) {
    const int i1 = rest[4 * q], i2 = rest[4 * q + 1], i3 = rest[4 * q + 2];
    if (newton_bond || i1 < nlocal) {
      f[i1][0] += f1x[q];
      f[i1][1] += f1y[q];
      f[i1][2] += f1z[q];
    }
    if (newton_bond || i2 < nlocal) {
      f[i2][0] -= f1x[q] + f3x[q];
      f[i2][1] -= f1y[q] + f3y[q];
      f[i2][2] -= f1z[q] + f3z[q];
    }
    if (newton_bond || i3 < nlocal) {
      f[i3][0] += f3x[q];
      f[i3][1] += f3y[q];
      f[i3][2] += f3z[q];
    }
    if (evflag) {
      double f1[3] = {f1x[q], f1y[q], f1z[q]}, f3[3] = {f3x[q], f3y[q], f3z[q]};
      ev_tally(i1, i2, i3, nlocal, newton_bond, en[q], f1, f3, x[i1][0] - x[i2][0], x[i1][1] - x[i2][1],
               x[i1][2] - x[i2][2], x[i3][0] - x[i2][0], x[i3][1] - x[i2][1], x[i3][2] - x[i2][2]);
    }
  }
}

void AngleBundleBend::allocate()
{
  allocated = 1;
  const int n = atom->nangletypes;
  memory->create(k, n + 1, "angle:k");
  memory->create(setflag, n + 1, "angle:setflag");
  for (int i = 1; i <= n; ++i) setflag[i] = 0;
}

void AngleBundleBend::coeff(int narg, char **arg)
{
  if (narg != 2) error->all(FLERR, "angle_coeff for bundle/bend needs TYPE K (got {} args)", narg);
  if (!allocated) allocate();
  int ilo, ihi;
  utils::bounds(FLERR, arg[0], 1, atom->nangletypes, ilo, ihi, error);
  const double kone = utils::numeric(FLERR, arg[1], false, lmp);
  if (kone < 0.0) error->all(FLERR, "angle bundle/bend: K = {} must be >= 0", kone);
  int count = 0;
  for (int i = ilo; i <= ihi; ++i) {
    k[i] = kone;
    setflag[i] = 1;
    ++count;
  }
  if (count == 0) error->all(FLERR, "Incorrect args for angle coefficients");
}

double AngleBundleBend::equilibrium_angle(int /*i*/)
{
  return M_PI;
}

void AngleBundleBend::write_restart(FILE *fp)
{
  fwrite(&k[1], sizeof(double), atom->nangletypes, fp);
}

void AngleBundleBend::read_restart(FILE *fp)
{
  allocate();
  if (comm->me == 0) utils::sfread(FLERR, &k[1], sizeof(double), atom->nangletypes, fp, nullptr, error);
  MPI_Bcast(&k[1], atom->nangletypes, MPI_DOUBLE, 0, world);
  for (int i = 1; i <= atom->nangletypes; ++i) setflag[i] = 1;
}

void AngleBundleBend::write_data(FILE *fp)
{
  for (int i = 1; i <= atom->nangletypes; ++i) fprintf(fp, "%d %.17g\n", i, k[i]);
}

double AngleBundleBend::single(int type, int i1, int i2, int i3)
{
  double **x = atom->x;
  double ax = x[i1][0] - x[i2][0], ay = x[i1][1] - x[i2][1], az = x[i1][2] - x[i2][2];
  double bx = x[i3][0] - x[i2][0], by = x[i3][1] - x[i2][1], bz = x[i3][2] - x[i2][2];
  domain->minimum_image(FLERR, ax, ay, az);
  domain->minimum_image(FLERR, bx, by, bz);
  const double r1 = sqrt(ax * ax + ay * ay + az * az);
  const double r2 = sqrt(bx * bx + by * by + bz * bz);
  const double c = (ax * bx + ay * by + az * bz) / (r1 * r2);
  return k[type] * (1.0 + c) / r1;
}

// "k": the coefficient per angle type (1-based), as LAMMPS's own angle styles extract it
void *AngleBundleBend::extract(const char *str, int &dim)
{
  dim = 1;
  if (strcmp(str, "k") == 0) return (void *) k;
  return nullptr;
}
