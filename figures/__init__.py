"""The figures of the reproduce report and the dashboard, in one package.

``figures.data`` computes the numbers behind each figure from a campaign Dataset or the
sweep's results (reading only what it returns), ``figures.static`` draws them as matplotlib ``Figure``
objects (the reports' PNGs, the dashboard's static panes) and ``figures.interactive`` as
Bokeh figures (hover, zoom, selection) for the dashboard. Imports ``storage/`` only.
"""
