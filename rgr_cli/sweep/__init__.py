"""``sweep.py``: grids and searches of ``train.py`` runs as Ray Tune trials, and their aggregate tables.

:mod:`.config` (arguments, the grid, the search space), :mod:`.trial` (one trial = one ``train.py`` run),
:mod:`.runner` (Ray, Tune, the live view, resume), :mod:`.report` (results tables and curves from the run folders),
:mod:`.archive` (``--archive``: finished trials kept in git and restored on a fresh clone).
Ray is imported only inside :mod:`.runner` and :mod:`.trial`, so the rest works without the ``sweep`` extra.
"""
