"""Putting the flows on a Prefect server: ``register`` (deployments, work pool, zombie-run
automation), ``stack`` (the local server and workers, up and down) and ``soak``.

The flows never import this package's registration at their own import: the named grids live in
:mod:`flows.grid.catalog`, which ``register`` publishes; nothing here is imported by ``cabi_core``.
"""
