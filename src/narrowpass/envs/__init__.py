"""Gymnasium and PettingZoo adapters over :mod:`narrowpass.sim`, and rendering."""
