"""Geometry on arrays: the bottom layer of the method. See README.md in this folder."""
