"""The matplotlib set-up of every figure: a headless backend, imported only when a figure is
drawn."""

from __future__ import annotations


def pyplot():
    """matplotlib.pyplot on the Agg backend (files, no screen)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt
