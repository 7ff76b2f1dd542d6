"""Figures, by subject, drawn from results and saved series (never the reverse: nothing below imports them).

``run``     one run: the counterparts of the paper's Figs. 9-30, joint space, adaptation, measurement, and
            the comparisons of runs (errors, both interface profiles)
``sweep``   many runs: a Monte Carlo sweep's distribution and envelope, the controllers' envelope
``tuning``  tuning runs: the loss of a gradient run, CMA-ES against it, the held-out report
``reproduce`` the figure set of an asmc reproduce folder; ``saved`` asmc plot's (run files or such folders)
``animate`` a saved run as a clip; ``docs_figures`` the committed figures of docs/figures, with their manifest
``common``  what they share (the PNG writer, time axes with the trajectory's phases, log scales)

Colours and line styles come from ``asmc_jax.style``. Every PNG is written atomically.
"""
