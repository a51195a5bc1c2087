"""Analysis: observables of configurations, fits, equivalent surfaces, MDAnalysis Universes and
the analysis of a run directory."""
