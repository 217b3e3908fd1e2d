"""Analytic phantoms (torus, curved tubes, colon frame) and the synthetic CT colonography scan, with their truth."""
