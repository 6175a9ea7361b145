"""Body models: the open CC0 body, SMPL files, linear blend skinning.

See README.md in this folder.
"""
