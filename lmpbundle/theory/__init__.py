"""Theory beside the simulations: continuum linear stability and the fil-vK number of
materials. Imports nothing of lmpbundle but :mod:`lmpbundle.errors`."""
