"""Visualisation: a run's scene as arrays, the viser web viewer, the rerun logger of ``o2vmap map``.

:mod:`.scene_data` holds plain numpy arrays (testable without a browser); only :mod:`.viewer` imports viser and only
:mod:`.rerun_log` imports rerun, so everything else stays light.
"""
