"""The live monitor (``sbds-monitor``): the bus decoded through the DBC, plotted in a browser.

- :mod:`bench.monitor.feed`: listens (it cannot send) and keeps every stream as time series;
- :mod:`bench.monitor.page`: the bokeh page each browser session gets;
- :mod:`bench.monitor.server`: serves it on 127.0.0.1;
- :mod:`bench.monitor.cli`: the command line.
"""
