#include "angle_bundle_bend.h"

#include "atom.h"
#include "comm.h"
#include "domain.h"
#include "error.h"
#include "force.h"
#include "memory.h"
#include "neighbor.h"

#include <cmath>

using namespace LAMMPS_NS;

AngleBundleBend::AngleBundleBend(LAMMPS *lmp) : Angle(lmp), k(nullptr) {}

AngleBundleBend::~AngleBundleBend()
{
  if (allocated) {
    memory->destroy(setflag);
    memory->destroy(k);
  }
}

namespace {

// Forces on atoms 1 and 3 of every angle in the list (atom 2 takes minus their sum) and the
// energies, into the per-angle rows of `out` (f1x f1y f1z f3x f3y f3z e). Reads the angle list
// (4 ints per angle) and positions (3 doubles per atom) as flat arrays; no stores into atoms,
// so that the loop vectorises (gathers), one clone per instruction set.
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
__attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#endif
void bend_forces(int nangle, const int *al, const double *x, const double *k, double *out)
{
  double *__restrict f1x = out, *__restrict f1y = out + nangle, *__restrict f1z = out + 2 * nangle;
  double *__restrict f3x = out + 3 * nangle, *__restrict f3y = out + 4 * nangle, *__restrict f3z = out + 5 * nangle;
  double *__restrict en = out + 6 * nangle;
#pragma GCC ivdep
  for (int q = 0; q < nangle; ++q) {
    const int i1 = 3 * al[4 * q], i2 = 3 * al[4 * q + 1], i3 = 3 * al[4 * q + 2];
    const double K = k[al[4 * q + 3]];
    // a = x1 - x2 = -e_{n-1}, b = x3 - x2 = e_n
    const double ax = x[i1] - x[i2], ay = x[i1 + 1] - x[i2 + 1], az = x[i1 + 2] - x[i2 + 2];
    const double bx = x[i3] - x[i2], by = x[i3 + 1] - x[i2 + 1], bz = x[i3 + 2] - x[i2 + 2];
    const double r1 = sqrt(ax * ax + ay * ay + az * az), r2 = sqrt(bx * bx + by * by + bz * bz);
    const double i12 = 1.0 / (r1 * r2), i1r = r2 * i12, i2r = r1 * i12;    // 1/(r1 r2), 1/r1, 1/r2
    const double c = (ax * bx + ay * by + az * bz) * i12;
    en[q] = K * (1.0 + c) * i1r;
    // dE/da = K [ (b/(r1 r2) - c a/r1^2) / r1 - (1 + c) a / r1^3 ],  dE/db = K/r1 (a/(r1 r2) - c b/r2^2)
    const double Ki1 = K * i1r, s1 = Ki1 * i12;
    const double s2 = -Ki1 * (2.0 * c + 1.0) * i1r * i1r, s4 = -Ki1 * c * i2r * i2r;
    f1x[q] = -(s1 * bx + s2 * ax);
    f1y[q] = -(s1 * by + s2 * ay);
    f1z[q] = -(s1 * bz + s2 * az);
    f3x[q] = -(s1 * ax + s4 * bx);
    f3y[q] = -(s1 * ay + s4 * by);
    f3z[q] = -(s1 * az + s4 * bz);
  }
}

}    // namespace

void AngleBundleBend::compute(int eflag, int vflag)
{
  ev_init(eflag, vflag);
  double **x = atom->x;
  double **f = atom->f;
  int **anglelist = neighbor->anglelist;
  const int nanglelist = neighbor->nanglelist;
  const int nlocal = atom->nlocal;
  const int newton_bond = force->newton_bond;
  if (nanglelist == 0) return;
  if ((size_t) 7 * nanglelist > scratch.size()) scratch.resize((size_t) 7 * nanglelist);
  bend_forces(nanglelist, anglelist[0], x[0], k, scratch.data());

  const double *f1x = scratch.data(), *f1y = f1x + nanglelist, *f1z = f1x + 2 * nanglelist;
  const double *f3x = f1x + 3 * nanglelist, *f3y = f1x + 4 * nanglelist, *f3z = f1x + 5 * nanglelist;
  const double *en = f1x + 6 * nanglelist;
  for (int q = 0; q < nanglelist; ++q) {
    const int i1 = anglelist[q][0], i2 = anglelist[q][1], i3 = anglelist[q][2];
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
