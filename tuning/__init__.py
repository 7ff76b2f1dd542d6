"""Gain tuning experiments: ``asmc tune`` (gradients through MJX), the CMA-ES baseline, the C MuJoCo report."""
