"""The machinery behind ``train.py`` and ``evaluate.py``: configuration, curriculum, checkpoints, logging,
evaluation statistics, tables, plots and GIFs. Nothing here is needed to use the plugin itself."""
