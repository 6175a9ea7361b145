"""Benchmarks: speed cases printed as JSON, each beside a same-run reference. See README.md in this
folder.
"""
