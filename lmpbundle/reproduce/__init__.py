"""``lmpbundle reproduce``: the paper's figures recomputed (protocols and compact data, the
quantities compared, the panels, the report)."""
