/* fix bundle/contact: inter-filament springs on the distance of closest contact.

   fix ID group bundle/contact TOPOLOGY_FILE eps EPS [delta0 D0] [l0 L0] [zero_fz yes|no]

   E_coh = (eps/4) sum_{ordered neighbour pairs (i,j)} sum_n (Delta_{n,ij} - D0)^2 with
   Delta_{n,ij} the 3D distance from vertex (i,n) to the polyline of filament j. Atom IDs
   follow the lmpbundle layout: tag = (i-1) N_v + n + 1. Forces act in x and y only;
   zero_fz yes also zeroes the z force of every atom after adding them (the fixed z-layers, in
   the same pass: what a fix setforce NULL NULL 0.0 after this fix would do).

   Virial: the global virial of these forces is tallied (fix_modify virial, default yes), so
   compute pressure includes it; no per-atom virial. Reference: docs/plugin.md.

   Search: per ordered neighbour pair and chunk of layers, the owned layers of i run as one
   vectorised stream over the 2K segments of j around layer n + c, certified at both window
   edges with j's local slope (docs/model.md section 3); K and c adapt per pair and chunk from
   the previous evaluation. Contacts the stream leaves uncertified, and the filament ends, get
   the general outward window search (window_contact). */
#ifndef LMPBUNDLE_FIX_BUNDLE_CONTACT_H
#define LMPBUNDLE_FIX_BUNDLE_CONTACT_H

#include "fix.h"

#include <cmath>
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

  // the bundle, for bundle/minimize's preconditioner (spacing() is known after init())
  int filaments() const { return nfil; }
  int layers() const { return nlayer; }
  double cohesion() const { return eps; }
  double spacing() const { return l0; }
  const std::vector<int> &neighbour_start() const { return nbr_start; }    // CSR over filaments
  const std::vector<int> &neighbour_list() const { return nbr_list; }
  // the largest in-plane run of any segment over one layer (Delta0) at the last evaluation
  double largest_run() const;

 private:
  void read_topology(const char *path);
  void gather();
  void reset_windows();
  void compute_contacts();
  void tally_virial();
  double window_contact(int i, int n, int j, double &e, double &tested, double &widened);
  void missing(int filament, int layer, tagint needed_by);
  // the reach of the local tau in layers
  int reach_layers() const { return (int) std::ceil(kReach * delta0 / l0); }

  double eps, delta0, l0;
  bool zero_fz;                            // zero the z forces (fixed layers)
  int nfil, nlayer;
  std::vector<int> nbr_start, nbr_list;    // CSR adjacency over filaments (0-based)
  // the stream's window per ordered pair q and chunk g of kWindowChunk layers (entry q nchunk + g):
  // centre offset c and half-width K in 1..3, from the last evaluation
  static constexpr int kWindowChunk = 32;
  int nchunk;
  std::vector<signed char> centre, halfwidth;
  bigint evaluations;                      // compute_contacts calls (for the periodic K probe)
  std::vector<double> tau_local, tau;      // largest tilt slope of each filament
  std::vector<double> tau_hyp;             // (1 + tau^2)^(1/2)
  static constexpr double kReach = 2.0;      // local tau: heights within kReach delta0 of a vertex
  // vertex tables indexed by atom ID - 1 (filament-major, N_f N_v entries; only this rank's
  // local and ghost vertices are filled each evaluation, the others are NaN): position, the
  // in-plane segment to the next vertex and 1/|segment|^2 (3D), 1 if owned, cohesion force
  std::vector<double> X, Y, EX, EY, EINV, OWN, FX, FY;
  // per present vertex (i, n): the local tau of i, the largest slope of its segments within
  // reach_layers() of layer n (at most tau_i), (1 + that^2)^(1/2), and the squared reach within
  // which it holds (infinity, with tau_i, where one of those segments is not on this rank)
  std::vector<double> TL, SL, R2;
  std::vector<double> runs_scratch;        // local_runs' passes over one filament
  std::vector<int> lo, hi, plo, phi;       // owned [lo, hi) and present [plo, phi) layers per filament
  // per-layer scratch of one ordered pair, with kScratchPad entries before layer 0 and after the
  // last layer (the stream's force scatter reads up to 2K layers beyond its range, K <= 3)
  static constexpr int kScratchPad = 6;
  std::vector<double> gx, gy, so, st, flagged, en;
  std::vector<tagint> touched;             // ID - 1 of each local and ghost atom
  struct Run {
    int atom;         // first local or ghost atom index
    tagint vertex;    // its ID - 1
    int count;        // atoms with consecutive indices and IDs
  };
  std::vector<Run> runs;                   // touched as runs (one on a single rank)
  bigint built_at;                         // neighbor->ncalls when touched, lo, hi... were built
  int built_nlocal;
  double energy_local, energy_all;
  bool energy_valid;
  double stats_local[3], stats_all[3];     // segments tested, window widenings, window searches
};

}    // namespace LAMMPS_NS

#endif
