/* bundle/minimize: lmpbundle's preconditioned L-BFGS as a LAMMPS command, on any number of ranks.

   bundle/minimize etol ftol maxiter maxeval [memory M] [precondition tilted|straight|none] [shift S]

   Minimises the potential energy over the in-plane positions (x, y) of every atom of a bundle
   set up with fix bundle/contact (z is left alone: the fixed layers), with LAMMPS's own force
   evaluation, re-neighbouring and communication. The arguments and stop criteria are those of
   LAMMPS's minimize (energy tolerance: |E_k - E_{k-1}| <= etol (|E_k| + |E_{k-1}| + 1e-8) / 2;
   force tolerance: the 2-norm of the in-plane forces <= ftol; max iterations; max force
   evaluations) plus "linesearch failed" and "linesearch at energy tolerance" (the search failed
   where the full step along -P^-1 grad E would change E by no more than the energy tolerance:
   converged), and "max run". It prints a "Minimization stats" block in LAMMPS's
   format. The algorithm is that of lmpbundle.minimize.lbfgs (docs/minimizers.md): L-BFGS with H0 = gamma P^-1,
   P the straight bundle's Hessian (bundle_precondition.h), a strong-Wolfe line search and the
   same fall-backs. A LAMMPS min_style cannot be a plugin of the pinned wheel: it ships no min.h. */
#ifndef LMPBUNDLE_BUNDLE_MINIMIZE_H
#define LMPBUNDLE_BUNDLE_MINIMIZE_H

#include "command.h"

namespace LAMMPS_NS {

class BundleMinimize : public Command {
 public:
  BundleMinimize(class LAMMPS *lmp) : Command(lmp) {}
  void command(int, char **) override;
};

}    // namespace LAMMPS_NS

#endif
