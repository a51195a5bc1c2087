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

void AngleBundleBend::compute(int eflag, int vflag)
{
  ev_init(eflag, vflag);
  double **x = atom->x;
  double **f = atom->f;
  int **anglelist = neighbor->anglelist;
  const int nanglelist = neighbor->nanglelist;
  const int nlocal = atom->nlocal;
  const int newton_bond = force->newton_bond;
  double f1[3], f3[3];

  for (int q = 0; q < nanglelist; ++q) {
    const int i1 = anglelist[q][0], i2 = anglelist[q][1], i3 = anglelist[q][2];
    const int type = anglelist[q][3];
    // a = x1 - x2 = -e_{n-1}, b = x3 - x2 = e_n
    const double ax = x[i1][0] - x[i2][0], ay = x[i1][1] - x[i2][1], az = x[i1][2] - x[i2][2];
    const double bx = x[i3][0] - x[i2][0], by = x[i3][1] - x[i2][1], bz = x[i3][2] - x[i2][2];
    // two divisions per angle (1/r1, 1/r2); everything else multiplies
    const double i1r = 1.0 / sqrt(ax * ax + ay * ay + az * az);
    const double i2r = 1.0 / sqrt(bx * bx + by * by + bz * bz);
    const double c = (ax * bx + ay * by + az * bz) * i1r * i2r;
    const double K = k[type];
    const double eangle = K * (1.0 + c) * i1r;
    // dE/da = K [ (b/(r1 r2) - c a/r1^2) / r1 - (1 + c) a / r1^3 ],  dE/db = K/r1 (a/(r1 r2) - c b/r2^2)
    const double Ki1 = K * i1r, Ki12 = Ki1 * i1r * i2r;
    const double s1 = Ki12, s2 = -Ki1 * (2.0 * c + 1.0) * i1r * i1r;
    const double s3 = Ki12, s4 = -Ki1 * c * i2r * i2r;
    f1[0] = -(s1 * bx + s2 * ax);
    f1[1] = -(s1 * by + s2 * ay);
    f1[2] = -(s1 * bz + s2 * az);
    f3[0] = -(s3 * ax + s4 * bx);
    f3[1] = -(s3 * ay + s4 * by);
    f3[2] = -(s3 * az + s4 * bz);
    if (newton_bond || i1 < nlocal) {
      f[i1][0] += f1[0];
      f[i1][1] += f1[1];
      f[i1][2] += f1[2];
    }
    if (newton_bond || i2 < nlocal) {
      f[i2][0] -= f1[0] + f3[0];
      f[i2][1] -= f1[1] + f3[1];
      f[i2][2] -= f1[2] + f3[2];
    }
    if (newton_bond || i3 < nlocal) {
      f[i3][0] += f3[0];
      f[i3][1] += f3[1];
      f[i3][2] += f3[2];
    }
    if (evflag) ev_tally(i1, i2, i3, nlocal, newton_bond, eangle, f1, f3, ax, ay, az, bx, by, bz);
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
