"""Fitting the body (pose and shape) to users' scans, under clothing.

See README.md in this folder.
"""
