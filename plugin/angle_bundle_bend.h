/* angle_style bundle/bend: the paper's bending form E = K (1 + cos theta) / r1 per angle
   (atom1, atom2, atom3) = (n-1, n, n+1), r1 = |x_n - x_{n-1}| the length of the first
   segment, so that E = K (1 - T_{n-1}.T_n) / l_{n-1}; K = B.  angle_coeff TYPE K */
#ifndef LMPBUNDLE_ANGLE_BUNDLE_BEND_H
#define LMPBUNDLE_ANGLE_BUNDLE_BEND_H

#include "angle.h"

#include <vector>

namespace LAMMPS_NS {

class AngleBundleBend : public Angle {
 public:
  AngleBundleBend(class LAMMPS *);
  ~AngleBundleBend() override;
  void compute(int, int) override;
  void coeff(int, char **) override;
  double equilibrium_angle(int) override;
  void write_restart(FILE *) override;
  void read_restart(FILE *) override;
  void write_data(FILE *) override;
  double single(int, int, int, int) override;
  void *extract(const char *, int &) override;

 protected:
  double *k;
  std::vector<double> scratch;    // per-segment and per-angle rows of the last compute
  struct Chain {
    int first, count;    // angle list rows [first, first + count)
  };
  static constexpr int kMinChain = 8;    // shorter runs go the general way
  std::vector<Chain> chains;
  std::vector<int> rest;                 // the other angles, 4 ints each as in the angle list
  bigint chains_built_at;                // neighbor->ncalls when chains, rest were found
  int chains_built_n;
  void find_chains();
  void allocate();
};

}    // namespace LAMMPS_NS

#endif
