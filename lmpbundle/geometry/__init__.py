"""Geometry: cross-sections (lattices, disclinations, point sets), bundles (layers, twist seeds)
and quantities of positions alone. Imports nothing of lmpbundle but :mod:`lmpbundle.errors`."""
