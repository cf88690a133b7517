"""``twin export``: a twin output MCAP as tables (Parquet or CSV) for notebooks and PlotJuggler.

``mcap_read`` finds the twin's own channels through the file's indexes and hands back their JSON
payloads; ``decode`` turns those into Arrow tables (estimates, errors, stats) and forecast arrays;
``forecasts`` samples the forecasts on a tau grid beside the realised estimates and the hold and
constant-velocity baselines; ``tables`` names and documents the columns and writes the files.
The column dictionary is ``docs/export.md``.
"""
