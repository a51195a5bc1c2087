/* The bundle's Hessian as a preconditioner for bundle/minimize, on many ranks.

   Around a straight bundle the energy's Hessian in the in-plane displacements is, for x and y
   alike (docs/minimizers.md),

       P = (eps / 2) G (x) I_v  +  (B / l0^3) C (x) D^T D  +  shift I,

   G the graph Laplacian of the neighbour pairs (N_f x N_f), D the second difference along a
   filament ((N_v - 2) x N_v), C = I for the straight bundle. A filament tilted by a slope t
   bends more softly: its segments are longer, l = l0 (1 + t^2)^(1/2), and "tilted" takes
   C = diag((1 + t_f^2)^(-3/2)), t_f the rms slope of filament f at the start, and adds the
   slope stiffness omega C (x) D1^T D1 of a tilted state (D1 the first difference; omega from
   the start, lmpbundle/minimize/precondition.py states it). With
   C^(1/2) P C^(1/2)-congruence, P = (C^(1/2) (x) I) (H (x) I + (B / l0^3) I (x) D^T D + omega I (x) D1^T D1) (C^(1/2) (x) I),
   H = (eps/2) C^(-1/2) G C^(-1/2) + shift C^(-1) = U diag(mu) U^T, so that
   P^-1 g = (C^(-1/2) (x) I) U A_m^-1 U^T (C^(-1/2) (x) I) g with the pentadiagonal
   A_m = mu_m I + (B / l0^3) D^T D + omega D1^T D1: two matrix products (float32 BLAS, ranks split the layers)
   around N_f banded Cholesky solves along the filaments (ranks split the modes; an all-to-all
   turns one split into the other).

   Vectors live in layer blocks: rank r holds layers [start[r], start[r+1]) of every filament,
   entry (f, l, c) at f * 2 n_r + (l - start[r]) * 2 + c, n_r its layer count, c = 0, 1 for x, y. */
#ifndef LMPBUNDLE_BUNDLE_PRECONDITION_H
#define LMPBUNDLE_BUNDLE_PRECONDITION_H

#include <mpi.h>

#include <cstddef>
#include <vector>

namespace LAMMPS_NS {

struct LayerBlocks {
  int nfil = 0, nlayer = 0, me = 0, nprocs = 1;
  std::vector<int> start;    // nprocs + 1 layer boundaries
  int first() const { return start[me]; }
  int count(int rank) const { return start[rank + 1] - start[rank]; }
  int count() const { return count(me); }
  size_t size() const { return (size_t) nfil * 2 * count(); }
};

class StraightBundlePreconditioner {
 public:
  // nbr_start, nbr_list: the pair graph in CSR form (each pair in both rows); weight: C's
  // diagonal (N_f entries, > 0; all 1 for the straight bundle)
  StraightBundlePreconditioner(MPI_Comm world, const LayerBlocks &blocks, const std::vector<int> &nbr_start,
                               const std::vector<int> &nbr_list, const std::vector<double> &weight, double eps,
                               double shift);
  // the stiffnesses along the filaments, bending B and slope omega (docs/minimizers.md):
  // factorises the banded systems
  void set_bending(double B, double l0, double omega);
  // out = P^-1 g for vectors of this rank's layer block
  void apply(const double *g, double *out);

 private:
  MPI_Comm world;
  LayerBlocks blocks;
  std::vector<int> mode_start;       // nprocs + 1: rank r solves modes [mode_start[r], mode_start[r+1])
  std::vector<float> U;              // N_f x N_f row-major, U[f * N_f + m]: eigenvectors of G
  std::vector<double> mu;            // eigenvalues of H (> 0)
  std::vector<float> scale;          // C^(-1/2), per filament
  std::vector<double> M0, M1, M2;    // D^T D: diagonal, first and second superdiagonal
  std::vector<double> d, l1, l2;     // N_v x local modes: 1 / L_ii, L_{i,i-1}, L_{i,i-2} of A_m
  std::vector<float> gf;             // N_f x 2 n (this block): C^-1/2 g, then the solution
  std::vector<float> modes;          // 2 n x N_f: (U^T C^-1/2 g)^T, a row per (layer, c)
  std::vector<float> sendbuf, recvbuf;
  std::vector<double> pencil;        // 2 N_v x local modes: the banded solves' right-hand sides
  std::vector<int> scount, sdispl, rcount, rdispl;
  void to_pencils();
  void from_pencils();
};

/* The coarse correction of P^-1 for bundle/minimize (docs/minimizers.md, "The coarse correction").
   P misses the soft global modes of a leaned, twisted bundle: a change of lean together with the
   stretch of the cross-section it needs costs almost nothing, while P charges the lean its slope
   stiffness and the stretch its springs, and L-BFGS crawls along such modes for hundreds of
   evaluations. The correction adds Z (Z^T H Z)^-1 Z^T to P^-1: Z the per-layer affine displacements
   (the translation in x and y, and the four entries of a linear map of the positions about the
   layer's centroid) times the Legendre polynomials P_0 .. P_order of z, 6 (order + 1) directions;
   Z^T H Z the Hessian in them, measured by the caller (forward differences of the gradient). In
   an orthonormal basis of span Z its eigenvalues are taken by magnitude (positive semidefinite also
   where the state is not a minimum), and those below `floor` are left out: the symmetries of E (a
   rigid translation or rotation of the whole bundle), which the differences give as ~1e-7 eps,
   would otherwise be inverted into huge steps. Vectors live
   in the layer blocks of StraightBundlePreconditioner. */
class CoarseCorrection {
 public:
  // the directions at the positions x (this rank's layer block)
  CoarseCorrection(MPI_Comm world, const LayerBlocks &blocks, const double *x, int order);
  static int directions(int order) { return 6 * (order + 1); }
  int size() const { return k; }
  // direction j (field j % 6 times P_(j / 6)) on this rank's block
  void column(int j, double *out) const;
  // Z^T v, summed over the ranks (k entries)
  std::vector<double> project(const double *v) const;
  // the correction from Z^T H Z (k x k, entry (i, j) = z_i . H z_j, symmetrised here), its
  // eigenvalues of magnitude below floor left out; the smallest and largest eigenvalue of H in
  // span Z into range; returns how many eigenvalues it keeps
  int set_curvature(const std::vector<double> &zhz, double floor, double range[2]);
  // out += Z (Z^T H Z)^-1 Z^T v
  void add(const double *v, double *out) const;

 private:
  MPI_Comm world;
  LayerBlocks blocks;
  int order = 0, k = 0;
  std::vector<double> rel;         // the positions about their layer's centroid, laid out as the vectors
  std::vector<double> legendre;    // (order + 1) x this block's layers: P_p(z_l), z from -1 to 1
  std::vector<double> gram;        // Z^T Z (k x k)
  std::vector<double> inverse;     // (Z^T H Z)^-1 in the basis Z, as used by add (k x k)
  std::vector<double> field_sums(const double *v) const;
  void expand(const std::vector<double> &coef, double *out) const;
};

}    // namespace LAMMPS_NS

#endif
