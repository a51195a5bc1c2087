"""lmpbundle: topological defects in filament bundles, minimised with LAMMPS."""

__version__ = "0.1.0"
