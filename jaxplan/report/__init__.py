"""Reporting at the edge: statistics across seeds, figures (matplotlib), rendering and the Tk
viewer, and the generalization report. Nothing in the core imports these."""
