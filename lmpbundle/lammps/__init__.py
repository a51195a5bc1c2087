"""The LAMMPS interface: its environment (binaries, plugin, libmpi), data and dump files, decks,
LAMMPS processes and the in-process LAMMPS session driven by :mod:`lmpbundle.minimize.lbfgs`."""
