"""lmpbundle: topological defects in filament bundles, minimised with LAMMPS."""

__version__ = "0.1.0"


def load(path, task=None):
    """A data file or a run directory as an MDAnalysis Universe (see :func:`lmpbundle.analysis.universe.load`;
    imported on first use so the command line starts without MDAnalysis)."""
    from .analysis.universe import load as _load

    return _load(path, task)
