"""Figures shared by the reproduce report and the dashboard: one plotting module.

``figures.data`` computes the numbers from stores and sweep results (lazily: it reads
what it draws), ``figures.static`` draws matplotlib figures (the report's PNGs and the
dashboard's static panes), ``figures.interactive`` draws Bokeh figures (hover, zoom,
selection) for the dashboard. Imports ``storage/`` and ``plants/`` only.
"""
