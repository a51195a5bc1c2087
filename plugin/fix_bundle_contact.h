/* fix bundle/contact: inter-filament springs on the distance of closest contact.

   fix ID group bundle/contact TOPOLOGY_FILE eps EPS [delta0 D0] [l0 L0]

   E_coh = (eps/4) sum_{ordered neighbour pairs (i,j)} sum_n (Delta_{n,ij} - D0)^2 with
   Delta_{n,ij} the 3D distance from vertex (i,n) to the polyline of filament j. Atom IDs
   follow the lmpbundle layout: tag = (i-1) N_v + n + 1. Forces act in x and y only. */
#ifndef LMPBUNDLE_FIX_BUNDLE_CONTACT_H
#define LMPBUNDLE_FIX_BUNDLE_CONTACT_H

#include "fix.h"

#include <vector>

namespace LAMMPS_NS {

class FixBundleContact : public Fix {
 public:
  FixBundleContact(class LAMMPS *, int, char **);
  ~FixBundleContact() override;
  int setmask() override;
  void init() override;
  void setup(int) override;
  void min_setup(int) override;
  void post_force(int) override;
  void min_post_force(int) override;
  double compute_scalar() override;
  double compute_vector(int) override;
  int pack_reverse_comm(int, int, double *) override;
  void unpack_reverse_comm(int, int *, double *) override;
  double memory_usage() override;

 private:
  void read_topology(const char *path);
  void compute_contacts();
  void missing(int filament, int layer, tagint needed_by);

  double eps, delta0, l0;
  int nfil, nlayer;
  std::vector<int> nbr_start, nbr_list;    // CSR adjacency over filaments (0-based)
  std::vector<double> tau_local, tau;      // largest tilt slope of each filament
  std::vector<double> tau_hyp;             // (1 + tau^2)^(1/2)
  // one cache line per vertex, indexed by atom ID - 1 (global size N_f N_v; only this rank's
  // local and ghost vertices are filled each evaluation, the others are NaN): position, the
  // segment to the next vertex and 1/|segment|^2, accumulated cohesion force
  struct Vertex {
    double x, y, ex, ey, einv, fx, fy, pad;
  };
  std::vector<Vertex> vt;
  std::vector<tagint> touched;             // IDs - 1 filled in the last evaluation
  double **fc;                             // cohesion forces (x, y) incl. ghosts
  int maxfc;
  double energy_local, energy_all;
  bool energy_valid;
  double stats_local[2], stats_all[2];     // segments tested, window widenings
};

}    // namespace LAMMPS_NS

#endif
