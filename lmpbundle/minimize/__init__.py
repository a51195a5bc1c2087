"""Minimisation without LAMMPS: the minimiser settings and style names, the record of a minimum
(stop criteria, ``LMPBUNDLE_*`` log lines, step paths), the preconditioner and the L-BFGS."""
