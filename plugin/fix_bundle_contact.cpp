#include "fix_bundle_contact.h"

#include "atom.h"
#include "comm.h"
#include "domain.h"
#include "error.h"
#include "force.h"
#include "memory.h"
#include "update.h"

#include <cmath>
#include <cstdio>
#include <cstring>
#include <initializer_list>
#include <fstream>
#include <sstream>
#include <string>

using namespace LAMMPS_NS;
using namespace FixConst;

FixBundleContact::FixBundleContact(LAMMPS *lmp, int narg, char **arg) :
    Fix(lmp, narg, arg), eps(1.0), delta0(1.0), l0(-1.0), nfil(0), nlayer(0), fc(nullptr),
    maxfc(0), energy_local(0.0), energy_all(0.0), energy_valid(false)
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
  size_vector = 2;
  global_freq = 1;
  extscalar = 1;
  extvector = 0;
  energy_global_flag = 1;
  comm_reverse = 2;
  dynamic_group_allow = 0;
  tau_local.assign(nfil, 0.0);
  tau.assign(nfil, 0.0);
  tau_hyp.assign(nfil, 1.0);
  vt.assign((size_t) nfil * nlayer, Vertex{NAN, NAN, NAN, NAN, NAN, 0.0, 0.0, 0.0});
  stats_local[0] = stats_local[1] = stats_all[0] = stats_all[1] = 0.0;
}

FixBundleContact::~FixBundleContact()
{
  memory->destroy(fc);
}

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
  post_force(vflag);
}

void FixBundleContact::min_setup(int vflag)
{
  post_force(vflag);
}

void FixBundleContact::min_post_force(int vflag)
{
  post_force(vflag);
}

void FixBundleContact::post_force(int /*vflag*/)
{
  compute_contacts();
  double **f = atom->f;
  const int nlocal = atom->nlocal;
  for (int a = 0; a < nlocal; ++a) {
    f[a][0] += fc[a][0];
    f[a][1] += fc[a][1];
  }
}

void FixBundleContact::missing(int filament, int layer, tagint needed_by)
{
  error->one(FLERR, "fix bundle/contact: vertex {} of filament {} (atom {}), needed by atom {}, "
             "is not on rank {}; increase comm_modify cutoff",
             layer, filament + 1, (tagint) filament * nlayer + layer + 1, needed_by, comm->me);
}

void FixBundleContact::compute_contacts()
{
  const int nlocal = atom->nlocal;
  const int nall = nlocal + atom->nghost;
  if (atom->nmax > maxfc) {
    maxfc = atom->nmax;
    memory->destroy(fc);
    memory->create(fc, maxfc, 2, "bundle/contact:fc");
  }
  double **x = atom->x;
  tagint *tag = atom->tag;
  const double l02 = l0 * l0;

  // gather local and ghost vertices into tables ordered by atom ID (filament-major), so the
  // searches below walk contiguous memory; entries of vertices absent on this rank are NaN
  for (tagint t : touched) vt[t].x = vt[t].y = vt[t].ex = vt[t].ey = vt[t].einv = NAN;    // last call's
  touched.resize(nall);
  Vertex *V = vt.data();
  for (int a = 0; a < nall; ++a) {
    const tagint t = tag[a] - 1;
    touched[a] = t;
    V[t].x = x[a][0];
    V[t].y = x[a][1];
    V[t].fx = V[t].fy = 0.0;
  }
  // per-segment edge vectors and inverse squared lengths, shared by every query; tau_j
  std::fill(tau_local.begin(), tau_local.end(), 0.0);
  for (int a = 0; a < nall; ++a) {
    const tagint t = tag[a] - 1;
    if ((int) (t % nlayer) == nlayer - 1) continue;
    const double dx = V[t + 1].x - V[t].x, dy = V[t + 1].y - V[t].y;
    V[t].ex = dx;
    V[t].ey = dy;
    V[t].einv = 1.0 / (dx * dx + dy * dy + l02);    // NaN when vertex t+1 is absent
    if (a < nlocal) {
      const int i = (int) (t / nlayer);
      const double run = sqrt(dx * dx + dy * dy) / l0;
      if (std::isnan(run)) missing(i, (int) (t % nlayer) + 1, t + 1);
      if (run > tau_local[i]) tau_local[i] = run;
    }
  }
  MPI_Allreduce(tau_local.data(), tau.data(), nfil, MPI_DOUBLE, MPI_MAX, world);
  for (int j = 0; j < nfil; ++j) tau_hyp[j] = sqrt(1.0 + tau[j] * tau[j]);

  double e = 0.0, tested = 0.0, widened = 0.0;
  for (int a = 0; a < nlocal; ++a) {
    const tagint ta = tag[a] - 1;
    const int i = (int) (ta / nlayer), n = (int) (ta % nlayer);
    const double xa = V[ta].x, ya = V[ta].y;
    for (int q = nbr_start[i]; q < nbr_start[i + 1]; ++q) {
      const int j = nbr_list[q];
      const tagint base = (tagint) j * nlayer;
      const double tj = tau[j], sj = tau_hyp[j];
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
          const tagint s = base + m;
          const Vertex &v = V[s];
          if (std::isnan(v.einv)) missing(j, std::isnan(v.x) ? m : m + 1, ta + 1);
          const double rx = xa - v.x, ry = ya - v.y, rz = (n - m) * l0;
          double t = (rx * v.ex + ry * v.ey + rz * l0) * v.einv;
          t = t < 0.0 ? 0.0 : (t > 1.0 ? 1.0 : t);
          const double dx = rx - t * v.ex, dy = ry - t * v.ey, dz = rz - t * l0;
          const double d2 = dx * dx + dy * dy + dz * dz;
          tested += 1.0;
          if (d2 < best) {
            best = d2;
            bt = t;
            bdx = dx;
            bdy = dy;
            bs = s;
          }
        }
        const double zeta = k * l0;
        dist = sqrt(best);
        const double reach = dist * sj - tj * zeta;
        for (int side = 0; side < 2; ++side) {
          if (side ? up : down) continue;
          const tagint e = base + (side ? n + k : n - k);
          const double ex_ = xa - V[e].x, ey_ = ya - V[e].y;
          const double r2 = ex_ * ex_ + ey_ * ey_;
          const bool certified = tj * tj * r2 <= zeta * zeta ? r2 + zeta * zeta >= best
                                                             : (reach <= 0.0 || r2 >= reach * reach);
          if (certified) (side ? up : down) = true;
        }
        if (k == 2 && !(up && down)) widened += 1.0;
      }
      const double stretch = dist - delta0;
      e += 0.25 * eps * stretch * stretch;
      const double coef = 0.5 * eps * stretch / dist;    // dE/dDelta / Delta
      const double gx = coef * bdx, gy = coef * bdy;
      V[ta].fx -= gx;
      V[ta].fy -= gy;
      V[bs].fx += (1.0 - bt) * gx;
      V[bs].fy += (1.0 - bt) * gy;
      V[bs + 1].fx += bt * gx;
      V[bs + 1].fy += bt * gy;
    }
  }
  for (int a = 0; a < nall; ++a) {
    const tagint t = tag[a] - 1;
    fc[a][0] = V[t].fx;
    fc[a][1] = V[t].fy;
  }
  // forces on ghost segment ends go back to their owners
  comm->reverse_comm(this);
  energy_local = e;
  stats_local[0] = tested;
  stats_local[1] = widened;
  energy_valid = false;
}

double FixBundleContact::compute_scalar()
{
  if (!energy_valid) {
    MPI_Allreduce(&energy_local, &energy_all, 1, MPI_DOUBLE, MPI_SUM, world);
    MPI_Allreduce(stats_local, stats_all, 2, MPI_DOUBLE, MPI_SUM, world);
    energy_valid = true;
  }
  return energy_all;
}

double FixBundleContact::compute_vector(int index)
{
  compute_scalar();
  // 0: mean segments tested per contact, 1: contacts whose window went past 2 layers
  const double contacts = (double) nbr_list.size() * nlayer;
  if (index == 0) return contacts > 0 ? stats_all[0] / contacts : 0.0;
  return stats_all[1];
}

int FixBundleContact::pack_reverse_comm(int n, int first, double *buf)
{
  int m = 0;
  for (int k = first; k < first + n; ++k) {
    buf[m++] = fc[k][0];
    buf[m++] = fc[k][1];
  }
  return m;
}

void FixBundleContact::unpack_reverse_comm(int n, int *list, double *buf)
{
  int m = 0;
  for (int k = 0; k < n; ++k) {
    fc[list[k]][0] += buf[m++];
    fc[list[k]][1] += buf[m++];
  }
}

double FixBundleContact::memory_usage()
{
  return (double) maxfc * 2 * sizeof(double) + (double) (nbr_list.size() + nbr_start.size()) * sizeof(int) +
      2.0 * nfil * sizeof(double) + (double) vt.size() * sizeof(Vertex);
}
