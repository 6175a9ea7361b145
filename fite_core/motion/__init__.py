"""Pose sequences: files, built-in motions, retargeting to a body. See README.md in this folder."""
