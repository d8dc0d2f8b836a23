"""Gymnasium and PettingZoo adapters over :mod:`narrowpass.world.sim`, and rendering."""
