"""A Hydra sweeper whose ``params`` may be a list of grids (``hydra/sweeper=grids``)."""
