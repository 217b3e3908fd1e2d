"""How good a result is: quality measures, baseline maps, the QC page and the seam measure."""
